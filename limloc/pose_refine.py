"""Reference pose repair against the cloud: each reference is re-localized on its neighbours' lifted points.

Every reference image is lifted with the build's own per-image stage
(:func:`limloc.stages.run_reference`). Then, in rounds: each image's keypoints are
matched with its pose neighbours' (the map's matcher); the neighbours' lifted points give 2D-3D
correspondences for it, and pycolmap's PnP RANSAC with its robust pose-only refinement
(:func:`limloc.localize.estimate_pose`) gives its new pose. The image's own lifted points are not
used, so the estimate does not depend on where its pose started. Images that moved more than the
tolerance are lifted again with their new pose, and the rounds repeat until no pose moves more than
the tolerance. An image whose PnP fails keeps its pose, with the reason recorded; so does one
whose refined pose fits its neighbours' final points worse than its start pose (``reverted``).
Each image's fit is the lower median over its neighbours of their matches' median reprojection
residual (:func:`neighbour_score`), reported before and after (``score_start_px``, ``score_px``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from .camera import Pose, pose_error
from .errors import LimlocError
from .features import Features
from .matching import MatcherConfig, match_features, resolve_matcher


@dataclass(frozen=True)
class RefineConfig:
    """Pose refinement parameters.

    neighbors: pose neighbours whose lifted points localize each image.
    max_angle_deg: neighbours face within this angle.
    ransac_px: PnP RANSAC threshold in pixels.
    min_inliers: fewer PnP inliers keeps the pose unrefined.
    tol_m, tol_deg: a pose that moves less than both in a round has converged.
    max_rounds: rounds of re-localization and re-lifting.
    """

    neighbors: int = 6
    max_angle_deg: float = 45.0
    ransac_px: float = 4.0
    min_inliers: int = 30
    tol_m: float = 5e-4
    tol_deg: float = 0.01
    max_rounds: int = 6
    matcher: MatcherConfig = field(default_factory=MatcherConfig)

    def __post_init__(self):
        if self.neighbors < 1 or self.max_rounds < 1:
            raise LimlocError("refine neighbors and max_rounds must be >= 1")
        if not (self.ransac_px > 0 and self.tol_m > 0 and self.tol_deg > 0):
            raise LimlocError("refine ransac_px, tol_m and tol_deg must be positive")
        if self.min_inliers < 4:
            raise LimlocError(f"refine min_inliers must be >= 4, got {self.min_inliers}")


@dataclass(frozen=True)
class Lifted:
    """One reference's keypoints and their lifted world points ((N, 3), NaN where not lifted)."""

    features: Features
    xyz: np.ndarray


@dataclass
class Refinement:
    """poses: {name: refined cam_from_world}; moved: {name: {"dt_m", "dr_deg"}} from the start;
    failed: {name: reason} for images that kept their pose; rounds: rounds run; history: max
    movement per round; seconds: wall time."""

    poses: dict[str, Pose]
    moved: dict[str, dict]
    failed: dict[str, str]
    rounds: int
    history: list[dict]
    converged: bool
    seconds: float
    inliers: dict[str, int] = field(default_factory=dict)


def lift_image(view, xyz: np.ndarray, build_config, spacing, features: Features | None = None) -> Lifted:
    """The build's per-image stage at the view's pose -> Lifted (features kept for re-lifts)."""
    from .stages import run_reference

    r = run_reference(view, xyz, build_config, with_ground_truth=False, spacing=spacing, keep_shelled=False,
                      features=features).result()
    pts = np.full((len(r.point_idx), 3), np.nan)
    hit = r.point_idx >= 0
    pts[hit] = r.points(xyz)
    return Lifted(r.features, pts)


def neighbours(name: str, poses: dict[str, Pose], k: int, max_angle_deg: float) -> list[str]:
    """The k other images nearest to ``name``'s centre among those facing within max_angle_deg."""
    p = poses[name]
    cos = np.cos(np.radians(max_angle_deg))
    cand = [(float(np.linalg.norm(q.center - p.center)), n) for n, q in poses.items()
            if n != name and float(q.viewing_direction @ p.viewing_direction) >= cos]
    return [n for _, n in sorted(cand)[:k]]


def correspondences(name: str, near: list[str], lifted: dict[str, Lifted], matches
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 2) keypoints of ``name``, (K, 3) the lifted points of the neighbour keypoints they match,
    (K,) index into ``near`` of the neighbour each comes from."""
    kp, pts, src = [np.zeros((0, 2))], [np.zeros((0, 3))], [np.zeros(0, np.int64)]
    own = lifted[name].features.keypoints
    for i, n in enumerate(near):
        m = matches(name, n)
        x = lifted[n].xyz[m[:, 1]]
        ok = np.isfinite(x).all(axis=1)
        kp.append(own[m[ok, 0]].astype(np.float64))
        pts.append(x[ok])
        src.append(np.full(int(ok.sum()), i, np.int64))
    return np.concatenate(kp), np.concatenate(pts), np.concatenate(src)


def neighbour_medians(residual: np.ndarray, src: np.ndarray, n_near: int) -> np.ndarray:
    """(n_near,) median residual of each neighbour's correspondences (inf for one without any)."""
    med = np.full(n_near, np.inf)
    for i in range(n_near):
        r = residual[src == i]
        if len(r):
            med[i] = float(np.median(r))
    return med


def neighbour_score(pose, kp: np.ndarray, pts: np.ndarray, src: np.ndarray, n_near: int, camera) -> float:
    """How well a pose fits an image's neighbours: the lower median over the neighbours of their
    correspondences' median reprojection residual (px; inf without any)."""
    from .qa import lower_median, reprojection_residuals

    med = neighbour_medians(reprojection_residuals(pts, kp, camera, pose), src, n_near)
    v = lower_median([m for m in med if np.isfinite(m)])
    return np.inf if v is None else v


def localize_on_neighbours(kp: np.ndarray, pts: np.ndarray, src: np.ndarray, n_near: int, camera, pnp,
                           factor: float = 2.0, floor_px: float = 0.5):
    """A pose that most neighbours agree with, then PnP on the neighbours that agree with it.

    One RANSAC over every neighbour's correspondences lets a close neighbour whose own pose is off
    (many matches, slightly wrong points that pass a loose threshold) outvote the rest. So each
    neighbour gives its own PnP candidate; the candidate with the lowest lower-median over the
    neighbours of their median residuals wins (a vote by neighbour, not by match); the neighbours
    whose median residual under it is within ``factor`` times the typical one (+ ``floor_px``) give
    the final PnP. Returns limloc.localize.PoseEstimate over the kept correspondences, and the
    (n_near,) bool of kept neighbours.
    """
    from .localize import PoseEstimate, estimate_pose
    from .qa import reprojection_residuals

    cands = []
    for i in range(n_near):
        sel = src == i
        if sel.sum() >= pnp.min_correspondences:
            e = estimate_pose(kp[sel], pts[sel], camera, pnp)
            if e.pose is not None:
                cands.append(e.pose)
    if not cands:
        return estimate_pose(kp, pts, camera, pnp), np.ones(n_near, bool)

    def score(pose):
        return neighbour_score(pose, kp, pts, src, n_near, camera)

    best = min(cands, key=score)
    med = neighbour_medians(reprojection_residuals(pts, kp, camera, best), src, n_near)
    keep = med <= factor * score(best) + floor_px
    est = estimate_pose(kp[keep[src]], pts[keep[src]], camera, pnp)
    if est.pose is None:
        return PoseEstimate(None, np.zeros(len(kp), bool), est.reason), keep
    return est, keep


def refine_poses(views, xyz: np.ndarray, build_config, config: RefineConfig = RefineConfig(),
                 spacing: float | None = None, progress: bool = False, log=None) -> Refinement:
    """Re-localize every reference on its neighbours' lifted points, re-lift, repeat until converged.

    Args:
        views: reference views (name, camera, pose, image) of one dataset.
        xyz: (P, 3) world cloud.
        build_config: limloc.build.BuildConfig for lifting (and its features and matcher).
        spacing: the cloud spacing for splatting (limloc.build.resolve_spacing), estimated when None.
        log: optional callable(str) for one line per round.
    """
    from .stages import resolve_spacing
    from .localize import LocalizeConfig

    t0 = time.perf_counter()
    views = list(views)
    if len(views) < 2:
        raise LimlocError(f"pose refinement needs at least two reference images, got {len(views)}")
    by_name = {v.name: v for v in views}
    if spacing is None:
        spacing = resolve_spacing(xyz, build_config.virtual_image)
    start = {v.name: v.pose for v in views}
    poses = dict(start)
    it = views
    if progress:
        from tqdm import tqdm

        it = tqdm(views, desc="lift", unit="img")
    lifted = {v.name: lift_image(v, xyz, build_config, spacing) for v in it}
    matcher = resolve_matcher(config.matcher, build_config.features)
    cache: dict[tuple[str, str], np.ndarray] = {}

    def matches(a: str, b: str) -> np.ndarray:
        # Features do not change with the pose: each pair is matched once.
        if (a, b) not in cache:
            if (b, a) in cache:
                return cache[(b, a)][:, ::-1]
            cache[(a, b)] = match_features(lifted[a].features, lifted[b].features, matcher).pairs
        return cache[(a, b)]

    pnp = LocalizeConfig(ransac_max_error_px=config.ransac_px, min_inliers=config.min_inliers,
                         min_correspondences=config.min_inliers)
    failed: dict[str, str] = {}
    inliers: dict[str, int] = {}
    history = []
    converged = False
    rounds = 0
    for rounds in range(1, config.max_rounds + 1):
        new = {}
        for n in poses:
            near = neighbours(n, poses, config.neighbors, config.max_angle_deg)
            kp, pts, src = correspondences(n, near, lifted, matches)
            est, _ = localize_on_neighbours(kp, pts, src, len(near), by_name[n].camera, pnp)
            if est.pose is not None:
                # A move must fit the neighbours better than the current pose does: with neighbours
                # that are themselves moving, this keeps the rounds from chasing each other.
                cam = by_name[n].camera
                if neighbour_score(est.pose, kp, pts, src, len(near), cam) >= \
                        neighbour_score(poses[n], kp, pts, src, len(near), cam):
                    inliers[n] = est.num_inliers
                    new[n] = poses[n]
                    continue
            if est.pose is None:
                failed[n] = est.reason
                new[n] = poses[n]
            else:
                failed.pop(n, None)
                inliers[n] = est.num_inliers
                new[n] = est.pose
        steps = {n: pose_error(new[n], poses[n]) for n in poses}
        moving = [n for n, (dt, dr) in steps.items() if dt > config.tol_m or dr > config.tol_deg]
        far = max(steps, key=lambda k: steps[k][1])
        history.append({"round": rounds, "moved": len(moving),
                        "max_dt_m": max(dt for dt, _ in steps.values()),
                        "max_dr_deg": steps[far][1], "max_dr_image": far,
                        "median_dr_deg": float(np.median([dr for _, dr in steps.values()]))})
        if log is not None:
            h = history[-1]
            log(f"round {rounds}: {h['moved']} poses moved more than the tolerance "
                f"(largest {1000 * h['max_dt_m']:.2f} mm, {h['max_dr_deg']:.3f} deg: {far}; median "
                f"{h['median_dr_deg']:.3f} deg)")
        poses = new
        if not moving:
            converged = True
            break
        for n in moving:
            lifted[n] = lift_image(replace(by_name[n], pose=poses[n]), xyz, build_config, spacing,
                                   lifted[n].features)
    # The final poses against the final points: a pose that fits its neighbours worse than the one
    # it started from (an image the rounds dragged along with wrong neighbours) goes back.
    scores, reverted = {}, []
    for n in poses:
        near = neighbours(n, poses, config.neighbors, config.max_angle_deg)
        kp, pts, src = correspondences(n, near, lifted, matches)
        cam = by_name[n].camera
        final, first = (neighbour_score(p, kp, pts, src, len(near), cam) for p in (poses[n], start[n]))
        if first < final:
            reverted.append(n)
            poses[n] = start[n]
        best = min(first, final)
        scores[n] = {"score_start_px": first if np.isfinite(first) else None,
                     "score_px": best if np.isfinite(best) else None}
    moved = {}
    for n in poses:
        dt, dr = pose_error(poses[n], start[n])
        moved[n] = {"dt_m": dt, "dr_deg": dr, **scores[n], **({"reverted": True} if n in reverted else {})}
    if log is not None and reverted:
        log(f"{len(reverted)} poses fit their neighbours worse than at the start and keep their start pose")
    return Refinement(poses, moved, failed, rounds, history, converged, time.perf_counter() - t0, inliers)


def refinement_report(ref: Refinement) -> dict:
    """The JSON form (stats.json's ``pose_refinement`` and refine-poses' report)."""
    dt = np.array([m["dt_m"] for m in ref.moved.values()])
    dr = np.array([m["dr_deg"] for m in ref.moved.values()])
    return {
        "images": {n: {**m, "inliers": ref.inliers.get(n), **({"failed": ref.failed[n]} if n in ref.failed else {})}
                   for n, m in ref.moved.items()},
        "rounds": ref.rounds, "converged": ref.converged, "history": ref.history,
        "failed": len(ref.failed), "seconds": round(ref.seconds, 3),
        "reverted": sum(1 for m in ref.moved.values() if m.get("reverted")),
        "summary": {"median_dt_m": float(np.median(dt)), "max_dt_m": float(dt.max()),
                    "median_dr_deg": float(np.median(dr)), "max_dr_deg": float(dr.max())},
    }
