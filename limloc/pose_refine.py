"""Reference pose repair against the cloud: each reference is re-localized on its neighbours' lifted points.

Every reference image is lifted with the build's own per-image stage
(:func:`limloc.stages.run_reference`, through the build's runners: :class:`Lifter`). Then, in
rounds: each image's keypoints are matched with its pose neighbours' (the map's matcher); the
neighbours' lifted points give 2D-3D correspondences for it, and pycolmap's PnP RANSAC with its
robust pose-only refinement (:func:`limloc.localize.estimate_pose`) gives its new pose. The image's
own lifted points are not used, so the estimate does not depend on where its pose started. Images
that moved more than the tolerance are lifted again with their new pose (a smaller step is not
taken: each pose stays the one its points were lifted at), and the rounds repeat until no pose
moves more than the tolerance. An image whose PnP fails keeps its pose, with the
reason recorded; so does one whose refined pose fits its neighbours' final points worse than its
start pose (``reverted``). Each image's fit is the lower median over its neighbours of their
matches' median reprojection residual (:func:`neighbour_score`), reported before and after
(``score_start_px``, ``score_px``).

``mode="offset"`` (:func:`refine_offsets`) models a rig calibration error instead of independent
pose errors: the poses are a sensor's (a depth camera's, a LiDAR's) and every image of one camera is
off by the same camera-from-sensor transform O, ``cam_from_world = O @ start``. Up to
``offset_images`` of the camera's images are lifted; with every image off the same way, the
neighbours' lifted points move with O, so PnP on them held fixed closes only about half of the gap
per round and settles centimetres from the truth. Instead each neighbour's point slides along the
neighbour's ray, moved by O, on the cloud's plane around it (:func:`sliding_residuals`), and O is
scipy's robust least-squares fit of those points' reprojections onto the matching keypoints
(:func:`offset_least_squares`); the images are lifted again with the new O, and the rounds stop
when O moves less than the tolerance. An O that brings fewer than ``min_offset_share`` of the pooled
correspondences within the RANSAC threshold explains too little of the data (the images are off
each their own way) and is not applied.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from .camera import Pose, pose_error
from .executors import threaded
from .errors import LimlocError
from .features import Features
from .matching import MatcherConfig, match_features, resolve_matcher


MODES = ("poses", "offset")


@dataclass(frozen=True)
class RefineConfig:
    """Pose refinement parameters.

    neighbors: pose neighbours whose lifted points localize each image.
    max_angle_deg: neighbours face within this angle.
    ransac_px: PnP RANSAC threshold in pixels.
    min_inliers: fewer PnP inliers keeps the pose unrefined.
    tol_m, tol_deg: a pose that moves less than both in a round has converged.
    max_rounds: rounds of re-localization and re-lifting.
    mode: "poses" (each reference on its own) or "offset" (one camera-from-sensor transform per
        camera, shared by its images; see the module notes).
    max_pooled: most correspondences in one camera's pooled least-squares fit ("offset"; evenly picked).
    offset_images: most images of one camera lifted and localized per round ("offset"; evenly
        picked in dataset order, neighbours among them): the offset is shared, so a sample fixes it.
    min_offset_share: least share of the pooled correspondences that the fitted offset must bring
        within ransac_px ("offset"). Below it the images' errors are not one shared offset (each
        image is off its own way): the camera keeps its recorded poses, failed with the share.
    """

    neighbors: int = 6
    max_angle_deg: float = 45.0
    ransac_px: float = 4.0
    min_inliers: int = 30
    tol_m: float = 5e-4
    tol_deg: float = 0.01
    max_rounds: int = 6
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    mode: str = "poses"
    max_pooled: int = 200000
    offset_images: int = 24
    min_offset_share: float = 0.2

    def __post_init__(self):
        if self.mode not in MODES:
            raise LimlocError(f"refine mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.max_pooled < 100:
            raise LimlocError(f"refine max_pooled must be >= 100, got {self.max_pooled}")
        if not 0 <= self.min_offset_share <= 1:
            raise LimlocError(f"refine min_offset_share must be in [0, 1], got {self.min_offset_share}")
        if self.offset_images < 2:
            raise LimlocError(f"refine offset_images must be >= 2, got {self.offset_images}")
        if self.neighbors < 1 or self.max_rounds < 1:
            raise LimlocError("refine neighbors and max_rounds must be >= 1")
        if not (self.ransac_px > 0 and self.tol_m > 0 and self.tol_deg > 0):
            raise LimlocError("refine ransac_px, tol_m and tol_deg must be positive")
        if self.min_inliers < 4:
            raise LimlocError(f"refine min_inliers must be >= 4, got {self.min_inliers}")


@dataclass(frozen=True)
class Lifted:
    """One reference's keypoints and their lifted world points ((N, 3), NaN where not lifted);
    normals: (N, 3) unit normals of the surface around each lifted point (NaN where none), when asked."""

    features: Features
    xyz: np.ndarray
    normals: np.ndarray | None = None


@dataclass
class Refinement:
    """poses: {name: refined cam_from_world}; moved: {name: {"dt_m", "dr_deg"}} from the start;
    failed: {name: reason} for images that kept their pose; rounds: rounds run; history: max
    movement per round; seconds: wall time. offsets ("offset" mode): per camera
    {"camera", "images", "cam_from_sensor" (4x4), "dt_m", "dr_deg", "inliers"}. results (asked
    for with ``keep_results``): the build's limloc.stages.ImageResult of each image lifted at its
    refined pose, by its limloc.executors.image_key: a build of the refined poses with the same
    cloud, config and ground-truth switch finds them under its own keys instead of lifting again."""

    poses: dict[str, Pose]
    moved: dict[str, dict]
    failed: dict[str, str]
    rounds: int
    history: list[dict]
    converged: bool
    seconds: float
    inliers: dict[str, int] = field(default_factory=dict)
    offsets: list[dict] = field(default_factory=list)
    results: dict[str, object] = field(default_factory=dict)


def lifted_from(result, stages, xyz: np.ndarray) -> Lifted:
    """Lifted from the build's per-image result (and its stages, for the surface normals)."""
    pts = np.full((len(result.point_idx), 3), np.nan)
    hit = result.point_idx >= 0
    pts[hit] = result.points(xyz)
    normals = surface_normals(result.features.keypoints, stages.vimg, xyz) if stages is not None else None
    return Lifted(result.features, pts, normals)


class Lifter:
    """Lifts reference images with the build's stage runner, through the build's own runners
    (:func:`limloc.executors.make_runner`): in this process, or on ``workers`` local processes
    started once for the whole refinement. ``normals``: with the surface normals ("offset" mode).
    Use as a context manager."""

    def __init__(self, xyz: np.ndarray, build_config, spacing, workers: int = 1, normals: bool = False,
                 with_ground_truth: bool = False, keep: bool = False):
        import tempfile

        self.xyz, self.config, self.spacing, self.normals = xyz, build_config, spacing, normals
        self.with_gt, self.keep = bool(with_ground_truth), keep
        self.workers = max(1, int(workers))
        self._scratch = tempfile.TemporaryDirectory(prefix="limloc-refine-") if self.workers > 1 else None
        self._runner = None
        # keep: each image's first and latest ImageResult with the pose it was lifted at.
        self.first: dict[str, tuple] = {}
        self.latest: dict[str, tuple] = {}

    def __enter__(self) -> "Lifter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None
        if self._scratch is not None:
            self._scratch.cleanup()
            self._scratch = None

    def __call__(self, views, features: dict[str, Features] | None = None, progress: bool = False
                 ) -> dict[str, Lifted]:
        """{name: Lifted} of the views at their poses (features: already extracted, by name)."""
        from pathlib import Path

        from .executors import make_runner

        views = list(views)
        if not views:
            return {}
        if self._runner is None:
            scratch = Path(self._scratch.name) if self._scratch is not None else None
            self._runner = make_runner(self.workers, None, max(len(views), self.workers),
                                       (self.xyz, self.config, self.with_gt, self.spacing, self.normals), scratch)
        feats = None if features is None else [features[v.name] for v in views]
        it = self._runner.run(views, lambda i, r: None, feats)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(views), desc="lift", unit="img")
        out = {}
        for i, (r, st) in it:
            v = views[i]
            out[v.name] = lifted_from(r, st, self.xyz)
            if self.keep:
                self.latest[v.name] = (v, r)
                self.first.setdefault(v.name, (v, r))
        return out

    def results_at(self, poses: dict[str, Pose]) -> dict[str, object]:
        """{image_key: ImageResult} of the kept lifts made at exactly these poses (the keys a build
        of this cloud, config and ground-truth switch gives those images)."""
        from .executors import build_key, image_key

        if not self.keep:
            return {}
        key = build_key(self.config, self.xyz, self.with_gt)
        out = {}
        for name, pose in poses.items():
            for v, r in (self.latest.get(name), self.first.get(name)):
                if v is not None and np.array_equal(v.pose.R, pose.R) and np.array_equal(v.pose.t, pose.t):
                    out[image_key(key, v, self.with_gt)] = r
                    break
        return out


def surface_normals(keypoints: np.ndarray, vimg, xyz: np.ndarray, radius_px: float = 3.0) -> np.ndarray:
    """(N, 3) unit normal of the cloud points drawn within ``radius_px`` of each keypoint (the
    smallest principal axis of at least 5 of them), NaN where fewer or where they are not planar."""
    from .virtual_image import pixel_of

    h, w = vimg.index.shape
    r = int(np.ceil(radius_px))
    g = np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    off = off[(off**2).sum(1) <= radius_px**2 + 1e-9]
    pix = pixel_of(keypoints)
    cols, rows = pix[:, None, 0] + off[None, :, 0], pix[:, None, 1] + off[None, :, 1]
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    idx = np.where(inside, vimg.index[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)], -1)
    ok = idx >= 0
    cnt = ok.sum(1)
    p = np.where(ok[..., None], np.asarray(xyz)[np.maximum(idx, 0)], 0.0)
    mean = p.sum(1) / np.maximum(cnt, 1)[:, None]
    d = np.where(ok[..., None], p - mean[:, None], 0.0)
    cov = np.einsum("nki,nkj->nij", d, d)
    val, vec = np.linalg.eigh(cov)
    normal = vec[:, :, 0]
    planar = (cnt >= 5) & (val[:, 0] <= 0.05 * val.sum(1))
    normal[~planar] = np.nan
    return normal


def neighbours(name: str, poses: dict[str, Pose], k: int, max_angle_deg: float) -> list[str]:
    """The k other images nearest to ``name``'s centre among those facing within max_angle_deg."""
    p = poses[name]
    cos = np.cos(np.radians(max_angle_deg))
    cand = [(float(np.linalg.norm(q.center - p.center)), n) for n, q in poses.items()
            if n != name and float(q.viewing_direction @ p.viewing_direction) >= cos]
    return [n for _, n in sorted(cand)[:k]]


def sliding_correspondences(name: str, near: list[str], lifted: dict[str, Lifted], matches) -> dict:
    """As :func:`correspondences`, with what moves a lifted point when the neighbour's pose does:
    {"kp": (K, 2) keypoints of ``name``, "src": (K,) index into ``near``, "kp_near": (K, 2) the
    neighbour's keypoints, "xyz": (K, 3) their lifted points, "normal": (K, 3) the surface there}
    over the matches whose neighbour keypoint has a point and a planar surface."""
    return _matched(name, near, lifted, matches, sliding=True)


def correspondences(name: str, near: list[str], lifted: dict[str, Lifted], matches
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 2) keypoints of ``name``, (K, 3) the lifted points of the neighbour keypoints they match,
    (K,) index into ``near`` of the neighbour each comes from."""
    c = _matched(name, near, lifted, matches, sliding=False)
    return c["kp"], c["xyz"], c["src"]


def _matched(name: str, near: list[str], lifted: dict[str, Lifted], matches, sliding: bool) -> dict:
    """The matches of ``name`` with each neighbour whose neighbour keypoint was lifted (and, when
    ``sliding``, has a surface normal), as arrays over all neighbours."""
    keys = ("kp", "src", "xyz") + (("kp_near", "normal") if sliding else ())
    out = {k: [] for k in keys}
    own = lifted[name].features.keypoints
    for i, n in enumerate(near):
        m = matches(name, n)
        x = lifted[n].xyz[m[:, 1]]
        ok = np.isfinite(x).all(axis=1)
        if sliding:
            nrm = lifted[n].normals[m[:, 1]]
            ok &= np.isfinite(nrm).all(axis=1)
            out["kp_near"].append(lifted[n].features.keypoints[m[ok, 1]].astype(np.float64))
            out["normal"].append(nrm[ok])
        out["kp"].append(own[m[ok, 0]].astype(np.float64))
        out["src"].append(np.full(int(ok.sum()), i, np.int64))
        out["xyz"].append(x[ok])
    empty = {"kp": (0, 2), "src": (0,), "xyz": (0, 3), "kp_near": (0, 2), "normal": (0, 3)}
    return {k: np.concatenate(v) if v else np.zeros(empty[k], np.int64 if k == "src" else np.float64)
            for k, v in out.items()}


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
                           factor: float = 2.0, floor_px: float = 0.5, estimate=None):
    """A pose that most neighbours agree with, then PnP on the neighbours that agree with it.

    One RANSAC over every neighbour's correspondences lets a close neighbour whose own pose is off
    (many matches, slightly wrong points that pass a loose threshold) outvote the rest. So each
    neighbour gives its own PnP candidate; the candidate with the lowest lower-median over the
    neighbours of their median residuals wins (a vote by neighbour, not by match); the neighbours
    whose median residual under it is within ``factor`` times the typical one (+ ``floor_px``) give
    the final PnP. Returns limloc.localize.PoseEstimate over the kept correspondences, and the
    (n_near,) bool of kept neighbours.

    estimate: optional ``estimate(used, kp, pts)`` -> PoseEstimate, the PnP of the correspondences
    of the neighbours ``used`` (a tuple of indices); it must equal
    ``limloc.localize.estimate_pose(kp, pts, camera, pnp)`` (a memo of it, say).
    """
    from .localize import PoseEstimate, estimate_pose
    from .qa import reprojection_residuals

    if estimate is None:
        def estimate(used, k, p):
            return estimate_pose(k, p, camera, pnp)

    cands = []
    for i in range(n_near):
        sel = src == i
        if sel.sum() >= pnp.min_correspondences:
            e = estimate((i,), kp[sel], pts[sel])
            if e.pose is not None:
                cands.append(e.pose)
    if not cands:
        return estimate(tuple(range(n_near)), kp, pts), np.ones(n_near, bool)

    def score(pose):
        return neighbour_score(pose, kp, pts, src, n_near, camera)

    best = min(cands, key=score)
    med = neighbour_medians(reprojection_residuals(pts, kp, camera, best), src, n_near)
    keep = med <= factor * score(best) + floor_px
    est = estimate(tuple(np.flatnonzero(keep).tolist()), kp[keep[src]], pts[keep[src]])
    if est.pose is None:
        return PoseEstimate(None, np.zeros(len(kp), bool), est.reason), keep
    return est, keep


def refine_poses(views, xyz: np.ndarray, build_config, config: RefineConfig = RefineConfig(),
                 spacing: float | None = None, progress: bool = False, log=None, workers: int = 1,
                 with_ground_truth: bool = False, keep_results: bool = False) -> Refinement:
    """Re-localize every reference on its neighbours' lifted points, re-lift, repeat until converged.

    Args:
        views: reference views (name, camera, pose, image) of one dataset.
        xyz: (P, 3) world cloud.
        build_config: limloc.build.BuildConfig for lifting (and its features and matcher).
        spacing: the cloud spacing for splatting (limloc.build.resolve_spacing), estimated when None.
        log: optional callable(str) for one line per round.
        workers: local processes that lift the images (the build's runner; the same result).
        with_ground_truth, keep_results: lift with the build's ground-truth switch and return the
            lifts made at the refined poses (Refinement.results) for a build of them to reuse; that
            build must run with this cloud array, config (its spacing resolved,
            limloc.stages.resolve_config) and switch, else its keys differ and it lifts anew.
    """
    from .stages import resolve_spacing

    t0 = time.perf_counter()
    views = list(views)
    if len(views) < 2:
        raise LimlocError(f"pose refinement needs at least two reference images, got {len(views)}")
    if spacing is None:
        spacing = resolve_spacing(xyz, build_config.virtual_image)
    with Lifter(xyz, build_config, spacing, workers, normals=config.mode == "offset",
                with_ground_truth=with_ground_truth, keep=keep_results) as lift:
        if config.mode == "offset":
            ref = refine_offsets(views, build_config, config, lift, progress, log, t0)
        else:
            ref = _refine_each(views, build_config, config, lift, progress, log, t0)
        ref.results = lift.results_at(ref.poses)
    return ref


def _refine_each(views, build_config, config: RefineConfig, lift: Lifter, progress: bool, log, t0: float
                 ) -> Refinement:
    """``mode="poses"`` of :func:`refine_poses`."""
    by_name = {v.name: v for v in views}
    start = {v.name: v.pose for v in views}
    poses = dict(start)
    lifted = lift(views, progress=progress)
    matches = _PairMatcher(lifted, config, build_config)
    pnp = _pnp_config(config)
    pnp_memo = _PnPMemo(pnp)
    failed: dict[str, str] = {}
    inliers: dict[str, int] = {}
    history = []
    converged = False
    rounds = 0
    for rounds in range(1, config.max_rounds + 1):
        near = {n: neighbours(n, poses, config.neighbors, config.max_angle_deg) for n in poses}
        matches.prefetch([(n, m) for n in poses for m in near[n]], lift.workers)

        def relocalize(n, poses=poses, near=near):
            kp, pts, src = correspondences(n, near[n], lifted, matches)
            return _refine_one(poses[n], kp, pts, src, len(near[n]), by_name[n].camera, pnp,
                               pnp_memo.estimator(n, near[n], by_name[n].camera))

        # Each image's PnP reads the last round's points only, so the images run on threads
        # (pycolmap and numpy release the GIL), one per lifting worker; results are taken in order.
        new = {}
        for n, (pose, reason, count) in zip(poses, threaded(relocalize, poses, lift.workers)):
            new[n] = pose
            if reason is not None:
                failed[n] = reason
            else:
                failed.pop(n, None)
                inliers[n] = count
        steps = {n: pose_error(new[n], poses[n]) for n in poses}
        moving = [n for n, (dt, dr) in steps.items() if dt > config.tol_m or dr > config.tol_deg]
        far = max(steps, key=lambda k: steps[k][1])
        runs, memo = pnp_memo.round_counts()
        history.append({"round": rounds, "moved": len(moving), "pnp_runs": runs, "pnp_reused": memo,
                        "max_dt_m": max(dt for dt, _ in steps.values()),
                        "max_dr_deg": steps[far][1], "max_dr_image": far,
                        "median_dr_deg": float(np.median([dr for _, dr in steps.values()]))})
        if log is not None:
            h = history[-1]
            log(f"round {rounds}: {h['moved']} poses moved more than the tolerance "
                f"(largest {1000 * h['max_dt_m']:.2f} mm, {h['max_dr_deg']:.3f} deg: {far}; median "
                f"{h['median_dr_deg']:.3f} deg)")
        # A step within the tolerance is not taken: every pose stays the one its points were lifted
        # at, so the final poses are those of the final lifts (which a build of them reuses).
        step = set(moving)
        poses = {n: new[n] if n in step else poses[n] for n in poses}
        if not moving:
            converged = True
            break
        lifted.update(lift([replace(by_name[n], pose=poses[n]) for n in moving],
                           {n: lifted[n].features for n in moving}))
        pnp_memo.relifted(moving)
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


class _PairMatcher:
    """matches(a, b) -> (M, 2) keypoint index pairs; features do not change with the pose, so
    each pair is matched once, in the orientation it was first asked for."""

    def __init__(self, lifted: dict[str, Lifted], config: RefineConfig, build_config):
        self.lifted = lifted
        self.matcher = resolve_matcher(config.matcher, build_config.features)
        self.cache: dict[tuple[str, str], np.ndarray] = {}

    def _match(self, pair: tuple[str, str]) -> np.ndarray:
        a, b = pair
        return match_features(self.lifted[a].features, self.lifted[b].features, self.matcher).pairs

    def __call__(self, a: str, b: str) -> np.ndarray:
        if (a, b) not in self.cache:
            if (b, a) in self.cache:
                return self.cache[(b, a)][:, ::-1]
            self.cache[(a, b)] = self._match((a, b))
        return self.cache[(a, b)]

    def prefetch(self, pairs, threads: int) -> None:
        """Match the pairs not matched yet, on threads; which orientation a pair is kept in
        follows the order of ``pairs`` (as if asked for one by one), not the threads' timing."""
        new: dict[tuple[str, str], None] = {}
        for a, b in pairs:
            if (a, b) not in self.cache and (b, a) not in self.cache and (b, a) not in new:
                new[(a, b)] = None
        self.cache.update(zip(new, threaded(self._match, new, threads)))


class _PnPMemo:
    """The PnP of an image on some neighbours' points, remembered until one of those neighbours is
    lifted again: the correspondences (the pair's matches, the neighbour's points) and the seeded
    RANSAC are then the same, so is its result. Most neighbours of a round did not move."""

    def __init__(self, pnp):
        self.pnp = pnp
        self.version: dict[str, int] = {}
        self.memo: dict[str, dict] = {}  # image -> {(neighbour, version) pairs: PoseEstimate}
        self.counts: dict[str, list[int]] = {}  # image -> [PnP runs, taken from the memo] this round

    def relifted(self, names) -> None:
        for n in names:
            self.version[n] = self.version.get(n, 0) + 1

    def estimator(self, name: str, near: list[str], camera):
        from .localize import estimate_pose

        # Only this round's keys stay: a neighbour lifted again never comes back to its old points.
        old, self.memo[name] = self.memo.get(name, {}), {}
        new = self.memo[name]
        count = self.counts[name] = [0, 0]  # each image's own: its thread alone writes it

        def estimate(used, kp, pts):
            key = tuple((near[i], self.version.get(near[i], 0)) for i in used)
            e = old.get(key)
            if e is None:
                e = new.get(key)
            if e is None:
                e = estimate_pose(kp, pts, camera, self.pnp)
                count[0] += 1
            else:
                count[1] += 1
            new[key] = e
            return e
        return estimate

    def round_counts(self) -> tuple[int, int]:
        """(PnP runs, PnP results taken from the memo) of this round's images."""
        return sum(c[0] for c in self.counts.values()), sum(c[1] for c in self.counts.values())


def _pnp_config(config: RefineConfig):
    from .localize import LocalizeConfig

    return LocalizeConfig(ransac_max_error_px=config.ransac_px, min_inliers=config.min_inliers,
                          min_correspondences=config.min_inliers)


def _offset_params(p: Pose) -> np.ndarray:
    """(6,) rotation vector (rad) and translation (m) of a small offset."""
    import cv2

    return np.concatenate([cv2.Rodrigues(np.asarray(p.R))[0].reshape(3), p.t])


def _offset_pose(x: np.ndarray) -> Pose:
    import cv2

    return Pose(cv2.Rodrigues(np.asarray(x[:3], np.float64).reshape(3, 1))[0], x[3:])


# A neighbour's point that slides farther than this along its plane is taken as off the plane.
MAX_SLIDE_M = 0.1
FAR_RESIDUAL_PX = 50.0


def sliding_residuals(x: np.ndarray, c: dict, R_s: np.ndarray, t_s: np.ndarray, camera) -> np.ndarray:
    """(2K,) reprojection residuals (px) of pooled correspondences under offset parameters x.

    Each neighbour keypoint's point slides along the neighbour's ray, moved by the offset, to where
    it meets the surface plane at its lifted point; it is projected into the image that matched it.
    c: pooled :func:`sliding_correspondences` with "img" / "nbr" (K,) indices into R_s, t_s
    ((M, 3, 3), (M, 3): the sampled images' start poses) and "ray" ((K, 3) the neighbour keypoints'
    camera-frame rays).
    """
    O = _offset_pose(x)
    R = np.einsum("ij,mjk->mik", O.R, R_s)
    t = np.einsum("ij,mj->mi", O.R, t_s) + O.t
    Rj, tj = R[c["nbr"]], t[c["nbr"]]
    centre = -np.einsum("kji,kj->ki", Rj, tj)
    d = np.einsum("kji,kj->ki", Rj, c["ray"])
    s = np.einsum("ki,ki->k", c["normal"], c["xyz"] - centre) / np.einsum("ki,ki->k", c["normal"], d)
    X = centre + s[:, None] * d
    Xi = np.einsum("kij,kj->ki", R[c["img"]], X) + t[c["img"]]
    uv, ok = camera.project(Xi)
    r = uv - c["kp"]
    # A point that slides far off its lifted point has left its plane: a constant (no pull) residual.
    far = ~ok | ~np.isfinite(s) | (np.linalg.norm(X - c["xyz"], axis=1) > MAX_SLIDE_M)
    r[far] = FAR_RESIDUAL_PX
    return r.ravel()


def offset_least_squares(c: dict, R_s: np.ndarray, t_s: np.ndarray, camera, offset: Pose,
                         config: RefineConfig) -> tuple[Pose, int]:
    """The offset that best explains the pooled matches with sliding points (scipy's robust least
    squares, Cauchy loss at 1 px), from ``offset``, over the correspondences within 2 x ransac_px
    there. Returns (offset, correspondences within ransac_px at it)."""
    from scipy.optimize import least_squares

    x0 = _offset_params(offset)
    r0 = np.linalg.norm(sliding_residuals(x0, c, R_s, t_s, camera).reshape(-1, 2), axis=1)
    keep = r0 <= 2 * config.ransac_px
    if keep.sum() < config.min_inliers:
        return offset, int(keep.sum())
    ck = {k: v[keep] for k, v in c.items()}
    sol = least_squares(sliding_residuals, x0, args=(ck, R_s, t_s, camera), loss="cauchy", f_scale=1.0,
                        x_scale=1e-3, method="trf")
    new = _offset_pose(sol.x)
    r = np.linalg.norm(sliding_residuals(sol.x, c, R_s, t_s, camera).reshape(-1, 2), axis=1)
    return new, int((r <= config.ransac_px).sum())


def refine_offsets(views, build_config, config: RefineConfig, lift: Lifter, progress: bool = False,
                   log=None, t0: float | None = None) -> Refinement:
    """``mode="offset"`` of :func:`refine_poses`: one camera-from-sensor offset per camera."""
    t0 = time.perf_counter() if t0 is None else t0
    by_name = {v.name: v for v in views}
    start = {v.name: v.pose for v in views}
    groups = camera_groups(views)
    poses, failed, inliers, history, offsets = dict(start), {}, {}, [], []
    converged_all, rounds_run, scores = True, 0, {}
    for gi, group in enumerate(groups):
        cam = by_name[group[0]].camera
        pick = np.unique(np.linspace(0, len(group) - 1, min(len(group), config.offset_images)).round().astype(int))
        sample = [group[i] for i in pick]
        lifted = lift([by_name[n] for n in sample], progress=progress)
        matches = _PairMatcher(lifted, config, build_config)
        near = {n: neighbours(n, {m: start[m] for m in sample}, config.neighbors, config.max_angle_deg)
                for n in sample}
        features = {n: lifted[n].features for n in sample}
        R_s = np.stack([start[n].R for n in sample])
        t_s = np.stack([start[n].t for n in sample])
        slot = {n: i for i, n in enumerate(sample)}

        def pooled():
            parts = []
            for n in sample:
                c = sliding_correspondences(n, near[n], lifted, matches)
                c["img"] = np.full(len(c["kp"]), slot[n], np.int64)
                c["nbr"] = np.array([slot[near[n][j]] for j in c["src"]], np.int64)
                c["ray"] = cam.unproject(c.pop("kp_near"))
                parts.append(c)
            c = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
            if len(c["kp"]) > config.max_pooled:  # evenly picked: the same correspondences for the same data
                sel = np.linspace(0, len(c["kp"]) - 1, config.max_pooled).astype(np.int64)
                c = {k: v[sel] for k, v in c.items()}
            return c

        offset, converged, count, size = Pose.identity(), False, 0, 0
        for rounds in range(1, config.max_rounds + 1):
            rounds_run = max(rounds_run, rounds)
            c = pooled()
            size = len(c["kp"])
            new, count = offset_least_squares(c, R_s, t_s, cam, offset, config)
            dt, dr = pose_error(new, offset)
            history.append({"round": rounds, "camera": gi, "step_dt_m": dt, "step_dr_deg": dr, "inliers": count,
                            "pooled": size})
            if log is not None:
                log(f"round {rounds}: the camera offset moved {1000 * dt:.2f} mm, {dr:.4f} deg "
                    f"({count} of {size} correspondences within {config.ransac_px:g} px over {len(sample)} images)")
            offset = new
            if dt <= config.tol_m and dr <= config.tol_deg:
                converged = True
                break
            lifted.update(lift([replace(by_name[n], pose=offset @ start[n]) for n in sample], features))
        share = count / size if size else 0.0
        reason = None
        if count < config.min_inliers:
            reason = f"camera offset: {count} correspondences fit (< {config.min_inliers})"
        elif share < config.min_offset_share:
            reason = (f"camera offset: it brings {100 * share:.1f} % of {size} pooled correspondences within "
                      f"{config.ransac_px:g} px (< {100 * config.min_offset_share:g} %): the images are not off "
                      f"by one shared offset (refine each pose instead)")
        if reason is not None:
            failed.update({n: reason for n in group})
            converged_all = False
            offsets.append({"camera": cam.to_json(), "images": len(group), "sampled": len(sample), "failed": reason,
                            "inliers": count, "pooled": size})
            continue
        converged_all &= converged
        # Final check against the final points: an offset that fits worse than none goes back.
        data = {n: correspondences(n, near[n], lifted, matches) for n in sample}
        final = {n: neighbour_score(offset @ start[n], *data[n], len(near[n]), cam) for n in sample}
        first = {n: neighbour_score(start[n], *data[n], len(near[n]), cam) for n in sample}
        revert = _median_score(list(first.values())) < _median_score(list(final.values()))
        if revert:
            offset = Pose.identity()
        for n in group:
            poses[n] = offset @ start[n]
            inliers[n] = count
        for n in sample:
            best = first[n] if revert else final[n]
            scores[n] = {"score_start_px": first[n] if np.isfinite(first[n]) else None,
                         "score_px": best if np.isfinite(best) else None}
        dt, dr = pose_error(offset, Pose.identity())
        offsets.append({"camera": cam.to_json(), "images": len(group), "sampled": len(sample),
                        "cam_from_sensor": offset.matrix().tolist(), "dt_m": dt, "dr_deg": dr,
                        "inliers": count, "pooled": size, "converged": converged,
                        **({"reverted": True} if revert else {})})
    moved = {}
    for n in poses:
        dt, dr = pose_error(poses[n], start[n])
        moved[n] = {"dt_m": dt, "dr_deg": dr, **scores.get(n, {})}
    return Refinement(poses, moved, failed, rounds_run, history, converged_all, time.perf_counter() - t0, inliers,
                      offsets)


def camera_groups(views) -> list[list[str]]:
    """Names of the views grouped by camera (equal model, size and parameters), in first-seen order."""
    groups: dict = {}
    for v in views:
        groups.setdefault(v.camera, []).append(v.name)
    return list(groups.values())


def _median_score(values: list[float]) -> float:
    v = [x for x in values if np.isfinite(x)]
    return float(np.median(v)) if v else np.inf


def _refine_one(pose, kp, pts, src, n_near, camera, pnp, estimate=None) -> tuple[Pose, str | None, int | None]:
    """One image's new pose in a "poses" round (its current one when nothing better is found),
    with the reason its PnP failed (None when it did not) and the PnP's inliers."""
    est, _ = localize_on_neighbours(kp, pts, src, n_near, camera, pnp, estimate=estimate)
    if est.pose is None:
        return pose, est.reason, None
    # A move must fit the neighbours better than the current pose does: with neighbours that are
    # themselves moving, this keeps the rounds from chasing each other.
    if neighbour_score(est.pose, kp, pts, src, n_near, camera) >= neighbour_score(pose, kp, pts, src, n_near, camera):
        return pose, None, est.num_inliers
    return est.pose, None, est.num_inliers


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
        "mode": "offset" if ref.offsets else "poses",
        **({"offsets": ref.offsets} if ref.offsets else {}),
    }
