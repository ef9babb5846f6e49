"""Online localization on an hloc-format map: retrieval -> matching -> PnP RANSAC.

Per query: extract features, retrieve the top-k references, match against them (the map's
feature type decides the matcher: nearest neighbour for SIFT, LightGlue for the learned ones), collect the
2D-3D correspondences through the matched reference keypoints' 3D points, deduplicate them and
estimate ``cam_from_world`` with pycolmap's LO-RANSAC + refinement; then again from the retrieved
references nearest that pose. A learned matcher matches the best-ranked few first and the rest only
when their pose is not confident (``LocalizeConfig.match_first``). A failure is reported with a
reason and no pose; nothing is substituted for it.

Results are written in hloc's format (``name qw qx qy qz tx ty tz``, cam_from_world, one line
per localized query) with a ``log.json`` beside them.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap

from .camera import COLMAP_PIXEL_OFFSET, Camera, Pose
from .errors import LimlocError
from .features import FeatureConfig, Features, extract_features
from .geometry import local_origin, pose_in_world
from .matching import GLUE_FEATURES, MatcherConfig, Matches, match_features, resolve_matcher, write_matches_h5
from .retrieval import RETRIEVAL_MODES, RetrievalConfig, RetrievalIndex, build_index, query, query_by_pose

FAIL_NO_RETRIEVAL = "no retrieval candidates"
FAIL_FEW_MATCHES = "too few 2D-3D matches"
FAIL_PNP = "PnP failed"
# References matched first by a learned matcher (LocalizeConfig.match_first=None).
MATCH_FIRST_LEARNED = 3
# A query's keypoints when LocalizeConfig.query_max_keypoints is None, by feature type: the map's
# max_keypoints, capped here. A LightGlue pair's cost grows with the query's keypoints, and the
# strongest 1,024 of ALIKED and XFeat keep their recall against 2,048-keypoint references (README,
# learned features); DISK's did not (and its extraction, not matching, dominates its query).
QUERY_MAX_KEYPOINTS = {"aliked": 1024, "xfeat": 1024}


@dataclass(frozen=True)
class LocalizeConfig:
    """Online localization parameters.

    retrieval: ``vocab`` (VLAD on local descriptors) or ``poses`` (nearest reference poses to the
        query's prior pose, for debugging).
    ransac_max_error_px: PnP RANSAC inlier threshold in pixels (hloc's default is 12).
    min_correspondences: fewer 2D-3D matches than this is a failure before PnP.
    min_inliers: a PnP result with fewer inliers is a failure.
    ransac_seed: fixed seed for reproducible runs (None: random).
    matcher: ``auto`` (default) matches with the feature type's own matcher.
    nearest_refs: after a first pose from every retrieved reference, estimate it again from the
        matched references nearest to that pose (camera centre distance, among those facing within
        NEAR_MAX_ANGLE_DEG of it): they see the query's view with the least change, while far ones
        add matches that are slightly off yet pass a loose RANSAC threshold. 0 keeps the first pose.
        The second pose is used when it succeeds (at least min_inliers); else the first.
    match_first: match only the first this-many retrieved references for the first pose, and the
        other retrieved ones only when that pose fails or has fewer than ``confident_inliers``
        inliers; the nearest references of the second pose are chosen among all ``top_k`` retrieved
        (by pose) and matched when they were not yet. 0 matches all ``top_k`` at once. None (the
        default) takes MATCH_FIRST_LEARNED for the learned matchers, whose pairs cost 0.1-1 s on a
        CPU, and 0 for nn (a few ms per pair).
    confident_inliers: see match_first.
    features: query feature extraction; None takes the map's recorded configuration (its
        stats.json), else the SIFT defaults. A :class:`Localizer` holds the resolved config.
    query_max_keypoints: keypoints extracted per query image (the strongest). 0 keeps the
        extraction's own ``max_keypoints`` (the map's); None (the default) caps it at
        QUERY_MAX_KEYPOINTS for the feature types listed there.
    """

    retrieval: str = "vocab"
    top_k: int = 10
    nearest_refs: int = 3
    ransac_max_error_px: float = 12.0
    min_correspondences: int = 10
    min_inliers: int = 10
    refine: bool = True
    ransac_seed: int | None = 0
    matcher: MatcherConfig = MatcherConfig()
    retrieval_config: RetrievalConfig = RetrievalConfig()
    features: FeatureConfig | None = None
    match_first: int | None = None
    confident_inliers: int = 100
    query_max_keypoints: int | None = None

    def __post_init__(self):
        if self.retrieval not in RETRIEVAL_MODES:
            raise LimlocError(f"unknown retrieval mode {self.retrieval!r} (use {', '.join(RETRIEVAL_MODES)})")
        if self.top_k < 1:
            raise LimlocError(f"top-k must be >= 1, got {self.top_k}")
        if isinstance(self.nearest_refs, bool) or not isinstance(self.nearest_refs, (int, np.integer)) \
                or self.nearest_refs < 0:
            raise LimlocError(f"nearest_refs must be an integer >= 0, got {self.nearest_refs!r}")
        if not self.ransac_max_error_px > 0:
            raise LimlocError(f"ransac max error must be positive, got {self.ransac_max_error_px}")
        if self.min_correspondences < 4 or self.min_inliers < 4:
            raise LimlocError("min_correspondences and min_inliers must be >= 4 (P3P plus one check)")
        for k in ("match_first", "confident_inliers", "query_max_keypoints"):
            v = getattr(self, k)
            if v is None and k in ("match_first", "query_max_keypoints"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise LimlocError(f"{k} must be an integer >= 0, got {v!r}")


@dataclass(frozen=True)
class LocalizationMap:
    """A reference map in memory, shaped for localization.

    names: reference image names. features: {name: Features}.
    point_rows: {name: (N,) int64} row in ``xyz`` of each keypoint's 3D point, -1 for none.
    xyz: (P, 3) float64 world points. cameras, poses (cam_from_world): per reference name.
    feature_config: the extraction the reference features came from (the map's stats.json),
        None when not recorded.
    """

    names: tuple[str, ...]
    features: dict[str, Features]
    point_rows: dict[str, np.ndarray]
    xyz: np.ndarray
    cameras: dict[str, Camera]
    poses: dict[str, Pose]
    feature_config: FeatureConfig | None = None

    def __post_init__(self):
        for n in self.names:
            if n not in self.features or n not in self.point_rows:
                raise LimlocError(f"map: reference {n!r} has no features or point ids")
            if len(self.point_rows[n]) != len(self.features[n]):
                raise LimlocError(
                    f"map: reference {n!r} has {len(self.features[n])} keypoints "
                    f"but {len(self.point_rows[n])} point ids"
                )

    @staticmethod
    def from_reference_map(rmap) -> "LocalizationMap":
        """From :class:`limloc.mapio.ReferenceMap` (COLMAP point3D ids -> dense rows)."""
        names = tuple(rmap.names)
        ids = {n: np.asarray(rmap.point3d_ids(n), np.int64) for n in names}
        all_ids = np.concatenate([i[i >= 0] for i in ids.values()] + [np.zeros(0, np.int64)])
        uniq = np.unique(all_ids)
        xyz = np.asarray(rmap.points_xyz(uniq), np.float64).reshape(-1, 3) if len(uniq) else np.zeros((0, 3))
        rows = {}
        for n, i in ids.items():
            r = np.full(len(i), -1, np.int64)
            r[i >= 0] = np.searchsorted(uniq, i[i >= 0])
            rows[n] = r
        from .mapio import FEATURES_FILE, read_features_h5

        # One pass over the file instead of the lazy per-image reads; descriptors made
        # row-contiguous once here rather than on every match.
        feats = read_features_h5(Path(rmap.root) / FEATURES_FILE, names) if names else {}
        feats = {n: Features(f.keypoints, np.ascontiguousarray(f.descriptors), f.scores, f.image_size)
                 for n, f in feats.items()}
        return LocalizationMap(
            names, feats, rows, xyz,
            {n: rmap.camera(n) for n in names}, {n: rmap.pose(n) for n in names},
            map_feature_config(rmap.root),
        )

    @property
    def feature_name(self) -> str | None:
        return None if self.feature_config is None else self.feature_config.name

    def num_lifted(self, name: str) -> int:
        return int((self.point_rows[name] >= 0).sum())


@dataclass(frozen=True)
class PoseEstimate:
    """pose: cam_from_world or None. inliers: (K,) bool over the correspondences."""

    pose: Pose | None
    inliers: np.ndarray
    reason: str | None = None

    @property
    def success(self) -> bool:
        return self.pose is not None

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


@dataclass(frozen=True)
class QueryResult:
    name: str
    pose: Pose | None
    reason: str | None
    retrieved: list[tuple[str, float]]
    matches: dict[str, int]
    correspondences: int
    inliers: int
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)
    # The 2D-3D correspondences of the pose (after the nearest-reference stage, when it was used):
    # (K,) query keypoint indices, (K, 2) their pixels (centres at integers), (K, 3) world points
    # and (K,) bool PnP inlier mask (all False without a pose).
    keypoint_idx: np.ndarray | None = field(default=None, repr=False, compare=False)
    points2d: np.ndarray | None = field(default=None, repr=False, compare=False)
    points3d: np.ndarray | None = field(default=None, repr=False, compare=False)
    inlier_mask: np.ndarray | None = field(default=None, repr=False, compare=False)
    # {reference: Matches} of the query against each retrieved reference (for the hloc export).
    pair_matches: dict[str, Matches] | None = field(default=None, repr=False, compare=False)
    # The references whose matches gave the pose (the nearest ones when the second stage was used).
    pose_references: tuple[str, ...] = ()

    @property
    def success(self) -> bool:
        return self.pose is not None

    @property
    def inlier_points2d(self) -> np.ndarray | None:
        """(I, 2) pixels of the inlier correspondences."""
        return None if self.points2d is None else self.points2d[self.inlier_mask]

    @property
    def inlier_points3d(self) -> np.ndarray | None:
        """(I, 3) world points of the inlier correspondences."""
        return None if self.points3d is None else self.points3d[self.inlier_mask]

    def to_json(self) -> dict:
        d = {
            "name": self.name,
            "localized": self.success,
            "reason": self.reason,
            "retrieved": [[n, round(s, 5)] for n, s in self.retrieved],
            "matches": self.matches,
            "correspondences": self.correspondences,
            "inliers": self.inliers,
            "seconds": round(self.seconds, 4),
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
        }
        if self.pose is not None:
            d["qvec_wxyz"] = self.pose.qvec_wxyz().tolist()
            d["tvec"] = self.pose.t.tolist()
        return d

    @staticmethod
    def from_json(d: dict) -> "QueryResult":
        """Back from :meth:`to_json` (the correspondences are not kept there)."""
        pose = Pose.from_qvec_wxyz(d["qvec_wxyz"], d["tvec"]) if d.get("qvec_wxyz") is not None else None
        return QueryResult(name=d["name"], pose=pose, reason=d["reason"],
                           retrieved=[(n, float(s)) for n, s in d["retrieved"]], matches=dict(d["matches"]),
                           correspondences=int(d["correspondences"]), inliers=int(d["inliers"]),
                           seconds=float(d["seconds"]), timings=dict(d["timings"]))


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera: Camera,
                  config: LocalizeConfig = LocalizeConfig()) -> PoseEstimate:
    """Absolute pose from 2D-3D correspondences with pycolmap (LO-RANSAC + refinement).

    Args:
        points2d: (K, 2) pixel coordinates, centres at integers (+0.5 added for COLMAP here).
        points3d: (K, 3) world points.
    Returns:
        PoseEstimate with cam_from_world, or no pose and the reason.
    """
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    points3d = np.asarray(points3d, np.float64).reshape(-1, 3)
    if len(points2d) != len(points3d):
        raise LimlocError(f"PnP: {len(points2d)} 2D points but {len(points3d)} 3D points")
    k = len(points2d)
    if k < config.min_correspondences:
        return PoseEstimate(None, np.zeros(k, bool), f"{FAIL_FEW_MATCHES} ({k} < {config.min_correspondences})")
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(config.ransac_max_error_px)
    if config.ransac_seed is not None:
        est.ransac.random_seed = int(config.ransac_seed)
    ref = pycolmap.AbsolutePoseRefinementOptions()
    if not config.refine:
        ref.max_num_iterations = 0
    # Far from the frame's origin (a projected or ECEF map) the solver works on local coordinates.
    origin = local_origin(points3d)
    ret = pycolmap.estimate_and_refine_absolute_pose(
        points2d + COLMAP_PIXEL_OFFSET, points3d - origin, camera.colmap, est, ref
    )
    if ret is None:
        return PoseEstimate(None, np.zeros(k, bool), f"{FAIL_PNP} (RANSAC found no model)")
    inliers = np.asarray(ret["inlier_mask"], bool).reshape(-1)
    if inliers.sum() < config.min_inliers:
        return PoseEstimate(None, inliers, f"{FAIL_PNP} ({int(inliers.sum())} inliers < {config.min_inliers})")
    return PoseEstimate(pose_in_world(Pose.from_rigid3d(ret["cam_from_world"]), origin), inliers)


def correspondences_of(matches: dict[str, Matches], lmap: LocalizationMap, ref_names: list[str]
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(kp_idx (K,), rows (K,)) unique 2D-3D pairs through the matches of ``ref_names``."""
    kps, rows = [], []
    for ref in ref_names:
        m = matches[ref]
        r = lmap.point_rows[ref][m.pairs[:, 1]]
        ok = r >= 0
        kps.append(m.pairs[ok, 0])
        rows.append(r[ok])
    kp = np.concatenate(kps + [np.zeros(0, np.int64)])
    rw = np.concatenate(rows + [np.zeros(0, np.int64)])
    # One correspondence per (query keypoint, 3D point); a keypoint may keep several 3D points
    # (as hloc does) and RANSAC decides.
    pairs = np.unique(np.stack([kp, rw], axis=1), axis=0) if len(kp) else np.zeros((0, 2), np.int64)
    return pairs[:, 0], pairs[:, 1]


# Nearest references for the second pose: facing within this angle of the first pose.
NEAR_MAX_ANGLE_DEG = 30.0


def nearest_references(pose: Pose, names: list[str], poses: dict[str, Pose], k: int) -> list[str]:
    """The k of ``names`` whose camera centres are nearest to ``pose``'s, preferring those whose
    optical axis is within NEAR_MAX_ANGLE_DEG of its (then the rest, by distance)."""
    c, a = pose.center, pose.viewing_direction
    dist = np.array([np.linalg.norm(poses[n].center - c) for n in names])
    facing = np.array([float(poses[n].viewing_direction @ a) >= np.cos(np.radians(NEAR_MAX_ANGLE_DEG)) for n in names])
    order = np.lexsort((dist, ~facing))  # facing first, then by distance; stable for ties
    return [names[i] for i in order[:k]]


def query_feature_config(config: LocalizeConfig, map_features: FeatureConfig | None = None) -> FeatureConfig:
    """The extraction of query images: ``config.features`` (else ``map_features``, else SIFT's defaults)
    with ``config.query_max_keypoints`` applied. Idempotent: a resolved config resolves to itself."""
    features = config.features or map_features or FeatureConfig()
    n = config.query_max_keypoints
    if n is None:
        n = min(features.max_keypoints, QUERY_MAX_KEYPOINTS.get(features.name, features.max_keypoints))
    return replace(features, max_keypoints=int(n)) if n else features


def resolve_config(config: LocalizeConfig, lmap: LocalizationMap) -> LocalizeConfig:
    """``config`` with concrete query features (the map's when None, with the query's keypoint limit)
    and matcher (for that feature type).

    Raises:
        LimlocError: the query extractor differs from the one the map was built with.
    """
    features = query_feature_config(config, lmap.feature_config)
    if lmap.feature_config is not None and features.name != lmap.feature_config.name:
        raise LimlocError(
            f"map features are {lmap.feature_config.name} but queries would use {features.name}: "
            "localize with the map's feature type (drop --features)"
        )
    matcher = resolve_matcher(config.matcher, features)
    match_first = config.match_first
    if match_first is None:
        match_first = MATCH_FIRST_LEARNED if matcher.name in GLUE_FEATURES else 0
    return replace(config, features=features, matcher=matcher, match_first=match_first,
                   query_max_keypoints=features.max_keypoints)


class Localizer:
    """Holds a map and its retrieval index; localizes one query at a time.

    ``self.config`` is the resolved configuration (:func:`resolve_config`).
    """

    def __init__(self, lmap: LocalizationMap, config: LocalizeConfig = LocalizeConfig()):
        self.map = lmap
        config = resolve_config(config, lmap)
        self.config = config
        self.index: RetrievalIndex | None = None
        if config.retrieval == "vocab":
            self.index = build_index({n: lmap.features[n].descriptors for n in lmap.names}, config.retrieval_config)
        for n in lmap.names:
            if len(lmap.features[n]) and lmap.features[n].dim != lmap.features[lmap.names[0]].dim:
                raise LimlocError("map: reference descriptors have mixed dimensions")

    def retrieve(self, features: Features, prior: Pose | None) -> list[tuple[str, float]]:
        c = self.config
        if c.retrieval == "poses":
            if prior is None:
                raise LimlocError("retrieval 'poses' needs a prior pose for every query (query/extrinsics.json)")
            return query_by_pose(self.map.names, [self.map.poses[n] for n in self.map.names], prior,
                                 c.top_k, c.retrieval_config.max_angle_deg)
        return query(self.index, features.descriptors, c.top_k)

    def localize_features(self, name: str, features: Features, camera: Camera,
                          prior: Pose | None = None) -> QueryResult:
        """Localize pre-extracted query features (the timing excludes extraction)."""
        t0 = time.perf_counter()
        timings = {}
        retrieved = self.retrieve(features, prior)
        timings["retrieval"] = time.perf_counter() - t0
        if not retrieved:
            return QueryResult(name, None, FAIL_NO_RETRIEVAL, [], {}, 0, 0, time.perf_counter() - t0, timings)
        c = self.config
        names = [r for r, _ in retrieved]
        matches: dict[str, Matches] = {}
        spent = {"matching": 0.0, "pnp": 0.0}

        def match(refs):
            t = time.perf_counter()
            for r in refs:
                if r not in matches:
                    matches[r] = match_features(features, self.map.features[r], c.matcher)
            spent["matching"] += time.perf_counter() - t

        def pose_from(refs):
            match(refs)
            t = time.perf_counter()
            kp_, rows_ = correspondences_of(matches, self.map, refs)
            est_ = estimate_pose(features.keypoints[kp_], self.map.xyz[rows_], camera, c)
            spent["pnp"] += time.perf_counter() - t
            return kp_, rows_, est_

        # A first pose from the best-ranked references; the rest only when it is not confident.
        used = names[: c.match_first] if c.match_first else names
        kp, rows, est = pose_from(used)
        if len(used) < len(names) and (est.pose is None or est.num_inliers < c.confident_inliers):
            used = names
            kp, rows, est = pose_from(used)
        used = tuple(used)
        k = c.nearest_refs
        if est.pose is not None and 0 < k < len(retrieved):
            near = nearest_references(est.pose, names, self.map.poses, k)
            kp2, rows2, est2 = pose_from(near)
            if est2.pose is not None:
                kp, rows, est, used = kp2, rows2, est2, tuple(near)
        p2d, p3d = features.keypoints[kp], self.map.xyz[rows]
        timings.update(spent)
        ok = est.pose is not None and len(est.inliers) == len(kp)
        inl = est.inliers if ok else np.zeros(len(kp), bool)
        return QueryResult(
            name, est.pose, est.reason, retrieved, {r: len(m) for r, m in matches.items()},
            len(kp), est.num_inliers, time.perf_counter() - t0, timings, kp, p2d, p3d, inl, matches, used,
        )

    def localize_image(self, name: str, image: np.ndarray, camera: Camera,
                       prior: Pose | None = None) -> tuple[QueryResult, Features]:
        """Extract features and localize; the result's seconds include extraction."""
        t0 = time.perf_counter()
        feats = extract_features(image, self.config.features, what=name)
        t_ext = time.perf_counter() - t0
        res = self.localize_features(name, feats, camera, prior)
        timings = {"extract": t_ext, **res.timings}
        res = replace(res, seconds=res.seconds + t_ext, timings=timings)
        return res, feats


def map_feature_config(map_dir: str | os.PathLike) -> FeatureConfig | None:
    """The feature configuration a map was built with (its stats.json), None when not recorded."""
    from dataclasses import fields

    from .dataset import read_json

    path = Path(map_dir) / "stats.json"
    if not path.is_file():
        return None
    config = read_json(path, "a map's stats object").get("config", {})
    if not isinstance(config, dict):
        raise LimlocError(f"{path}: config must be an object, got {type(config).__name__}")
    cfg = config.get("features")
    if cfg is None:
        return None
    if not isinstance(cfg, dict):
        raise LimlocError(f"{path}: config.features must be an object, got {type(cfg).__name__}")
    known = {f.name for f in fields(FeatureConfig)}
    unknown = set(cfg) - known
    if unknown:
        raise LimlocError(f"{path}: unknown feature settings {sorted(unknown)}")
    try:
        return FeatureConfig(**cfg)
    except (TypeError, ValueError, OverflowError) as e:
        raise LimlocError(f"{path}: invalid feature settings ({e})") from e


# ---------------------------------------------------------------------------- results files


def write_results(path: str | os.PathLike, poses: dict[str, Pose]) -> Path:
    """hloc's results file: ``name qw qx qy qz tx ty tz`` (cam_from_world), one line each."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for name in sorted(poses):
        if any(ch.isspace() for ch in name):
            raise LimlocError(f"{path}: image name {name!r} contains whitespace (hloc splits on it)")
        q, t = poses[name].qvec_wxyz(), poses[name].t
        lines.append(" ".join([name] + [f"{x:.17g}" for x in (*q, *t)]))
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


def read_results(path: str | os.PathLike) -> dict[str, Pose]:
    """Parse an hloc results file into {name: cam_from_world}."""
    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: results file not found")
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise LimlocError(f"{path}:{i}: expected 'name qw qx qy qz tx ty tz', got {len(parts)} fields")
        try:
            w, x, y, z, *t = (float(v) for v in parts[1:])
        except ValueError as e:
            raise LimlocError(f"{path}:{i}: non-numeric pose value") from e
        q = np.array([x, y, z, w])
        if not np.isfinite(q).all() or not np.isfinite(t).all() or np.linalg.norm(q) < 1e-9:
            raise LimlocError(f"{path}:{i}: invalid quaternion or translation")
        out[parts[0]] = Pose.from_qvec_wxyz((w, x, y, z), t)
    return out


# ---------------------------------------------------------------------------- hloc export


def write_pairs(path: str | os.PathLike, pairs: list[tuple[str, str]]) -> Path:
    """hloc's pairs file: ``name0 name1`` per line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def write_queries_with_intrinsics(path: str | os.PathLike, cameras: dict[str, Camera]) -> Path:
    """hloc's query list with intrinsics: ``name MODEL W H params...`` (COLMAP convention)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(
        f"{n} {c.model} {c.width} {c.height} " + " ".join(f"{p:.17g}" for p in c.params) + "\n"
        for n, c in sorted(cameras.items())
    ))
    return path


def export_hloc(out_dir: str | os.PathLike, map_dir: str | os.PathLike | None, lmap: LocalizationMap,
                query_features: dict[str, Features], query_cameras: dict[str, Camera],
                results: list[QueryResult], matcher: MatcherConfig) -> Path:
    """The files hloc's localize_sfm reads, for the same queries and retrievals.

    out_dir/features.h5 (references + queries), matches.h5 (query-reference pairs),
    pairs-query.txt, queries_with_intrinsics.txt, and sfm/ (the map's model) when map_dir is given.
    The matches are the localizer's own (QueryResult.pair_matches) where the results carry them,
    else recomputed with ``matcher`` (``auto``: the map's feature type).
    """
    from .mapio import write_features_h5

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clash = set(query_features) & set(lmap.names)
    if clash:
        raise LimlocError(f"{out}: query names also name references: {sorted(clash)[:3]}")
    write_features_h5(out / "features.h5", {**lmap.features, **query_features})
    pairs, matches = [], {}
    matcher = resolve_matcher(matcher, lmap.feature_config or lmap.feature_name)
    for r in results:
        for ref, _ in r.retrieved:
            pairs.append((r.name, ref))
            q, f = query_features[r.name], lmap.features[ref]
            m = (r.pair_matches or {}).get(ref)
            if m is None:
                m = match_features(q, f, matcher)
            matches[(r.name, ref)] = (m, len(q), len(f))
    mpath = out / "matches.h5"
    if mpath.exists():
        mpath.unlink()
    write_matches_h5(mpath, matches)
    write_pairs(out / "pairs-query.txt", pairs)
    write_queries_with_intrinsics(out / "queries_with_intrinsics.txt", query_cameras)
    if map_dir is not None and (Path(map_dir) / "sfm").is_dir():
        shutil.copytree(Path(map_dir) / "sfm", out / "sfm", dirs_exist_ok=True)
    return out


# ---------------------------------------------------------------------------- a dataset


@dataclass(frozen=True)
class LocalizationRun:
    results: list[QueryResult]
    poses: dict[str, Pose]

    @property
    def localized(self) -> int:
        return len(self.poses)


def localize_queries(lmap: LocalizationMap, queries, config: LocalizeConfig = LocalizeConfig(),
                     localizer: Localizer | None = None, query_features: dict[str, Features] | None = None,
                     progress: bool = False, on_query=None) -> tuple[LocalizationRun, dict[str, Features]]:
    """Localize dataset query views (limloc.dataset.View); features are extracted unless given.

    on_query: called as on_query(index, view, QueryResult) after each query (e.g. rerun logging).
    Returns the run and the query features (for reuse across maps and for export).
    """
    loc = localizer or Localizer(lmap, config)
    feats = dict(query_features or {})
    results = []
    it = queries
    if progress:
        from tqdm import tqdm

        it = tqdm(queries, desc="localize", unit="img")
    for v in it:
        if v.name in feats:
            res = loc.localize_features(v.name, feats[v.name], v.camera, v.pose)
        else:
            res, feats[v.name] = loc.localize_image(v.name, v.load_image(grayscale=True), v.camera, v.pose)
        results.append(res)
        if on_query is not None:
            on_query(len(results) - 1, v, res)
    poses = {r.name: r.pose for r in results if r.pose is not None}
    return LocalizationRun(results, poses), feats


def write_run(out: str | os.PathLike, run: LocalizationRun, extra: dict | None = None) -> Path:
    """OUT/results.txt (hloc format) and OUT/log.json (per query); OUT is replaced when complete."""
    from .atomic import atomic_directory

    with atomic_directory(out, overwrite=True) as tmp:
        _write_run(tmp, run, extra)
    return Path(out)


def _write_run(out: Path, run: LocalizationRun, extra: dict | None) -> None:
    write_results(out / "results.txt", run.poses)
    secs = [r.seconds for r in run.results]
    log = {
        "queries": len(run.results),
        "localized": run.localized,
        "not_localized": len(run.results) - run.localized,
        "seconds_median": float(np.median(secs)) if secs else None,
        **(extra or {}),
        "per_query": [r.to_json() for r in run.results],
    }
    (out / "log.json").write_text(json.dumps(log, indent=1))
