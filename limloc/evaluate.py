"""Evaluation: build each method's map, localize every query, compare with ground truth.

Methods: ``limloc`` (LiM-Loc, default build), ``no-hpr`` (LiM-Loc with visibility mode
``none``), ``image-only`` (triangulation from known poses, :mod:`limloc.baseline`, with its default
triangulator), ``image-only-colmap`` and ``image-only-dlt`` (the same with COLMAP's point
triangulator or our multi-view DLT), ``limloc-rir`` and ``thin`` (reduced reference sets). Every map is
localized by the same :class:`limloc.localize.Localizer` with the same query features.
``features`` may name several extractors (``sift,aliked``): every method then runs once per
feature type, keyed ``<method>+<features>`` in results.json (one feature type keeps the plain
method names), each matched with its own matcher (LightGlue for the learned features).

Reported per method: recall (%) at the paper's thresholds plus (5 cm, 5 deg), median errors,
localized count, retrieval recall, map analysis (keypoints per reference image, lifted count and
ratio) and the 3D error of the map's keypoints against the depth map at the same pixel (the
paper's cumulative curve). ``degrade`` repeats LiM-Loc's localization with keypoints removed
evenly per image and with 3D positions shifted (the paper's analysis).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .atomic import Checkpoint, check_output, replace_directory, run_key, write_json_atomic
from .baseline import BaselineConfig, build_baseline_map
from .camera import Pose, pose_error
from .errors import LimlocError
from .features import EXTRACTORS, FeatureConfig, Features, extract_features, require_extractor
from .matching import GLUE_FEATURES, default_matcher, matcher_adaptive, matcher_precision, resolve_matcher
from .localize import LocalizationMap, LocalizeConfig, Localizer, QueryResult, query_feature_config, write_run
from .executors import CHECKPOINT_SUFFIX, checkpoint_dir
from .reduction import RIRConfig, reduce_views, thin_uniformly

METHODS = ("limloc", "image-only", "no-hpr", "limloc-rir", "thin", "image-only-colmap", "image-only-dlt")
DEFAULT_METHODS = METHODS[:5]
# The image-only maps: ``image-only`` uses BaselineConfig's default triangulator, the others name theirs.
IMAGE_ONLY_METHODS = {"image-only": None, "image-only-colmap": "colmap", "image-only-dlt": "dlt"}
# Methods whose reference set comes from Reference Image Reduction (thin: same count, uniform).
RIR_METHODS = ("limloc-rir", "thin")
# (key, metres, degrees): the paper's seven thresholds, then (5 cm, 5 deg).
THRESHOLDS = (
    ("1cm_1deg", 0.01, 1.0),
    ("3cm_1deg", 0.03, 1.0),
    ("5cm_1deg", 0.05, 1.0),
    ("10cm_1deg", 0.10, 1.0),
    ("10cm_10deg", 0.10, 10.0),
    ("25cm_10deg", 0.25, 10.0),
    ("1m_10deg", 1.0, 10.0),
    ("5cm_5deg", 0.05, 5.0),
)
KEYPOINT_ERROR_BINS_M = (0.01, 0.03, 0.05, 0.10, 0.25)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation parameters.

    max_queries: evaluate only the first n queries (sorted by name), for bounded runs.
    reference_every: use every n-th reference image (sorted by name) for every method's map.
    drop_fractions, shifts_m: the degradation study (with ``degrade``).
    overlap_min: a retrieved reference counts for retrieval recall when at least this fraction
        of its map points lies in the query's frustum at the ground-truth pose.
    """

    features: FeatureConfig = FeatureConfig()
    localize: LocalizeConfig = LocalizeConfig()
    baseline: BaselineConfig | None = None
    degrade: bool = False
    drop_fractions: tuple[float, ...] = (0.2, 0.5, 0.8)
    shifts_m: tuple[float, ...] = (0.01, 0.03, 0.10, 0.20)
    max_queries: int | None = None
    reference_every: int = 1
    rir: RIRConfig = RIRConfig()
    overlap_min: float = 0.2
    seed: int = 0

    def __post_init__(self):
        if self.max_queries is not None and self.max_queries < 1:
            raise LimlocError(f"max_queries must be >= 1, got {self.max_queries}")
        if self.reference_every < 1:
            raise LimlocError(f"reference_every must be >= 1, got {self.reference_every}")
        if any(not (0 <= f < 1) for f in self.drop_fractions):
            raise LimlocError(f"drop fractions must be in [0, 1), got {list(self.drop_fractions)}")
        if any(s < 0 for s in self.shifts_m):
            raise LimlocError(f"shifts must be >= 0, got {list(self.shifts_m)}")


# ---------------------------------------------------------------------------- metrics


def pose_errors(estimates: dict[str, Pose], truth: dict[str, Pose]) -> tuple[np.ndarray, np.ndarray]:
    """(N,) centre distance (m) and rotation angle (deg) per ground-truth query, inf if not localized."""
    names = sorted(truth)
    t = np.full(len(names), np.inf)
    r = np.full(len(names), np.inf)
    for i, n in enumerate(names):
        if n in estimates:
            t[i], r[i] = pose_error(estimates[n], truth[n])
    return t, r


def recall(t: np.ndarray, r: np.ndarray, thresholds=THRESHOLDS) -> dict[str, float]:
    """{threshold key: % of queries with t <= metres and r <= degrees}."""
    n = max(len(t), 1)
    return {k: round(100.0 * float(np.sum((t <= m) & (r <= d))) / n, 2) for k, m, d in thresholds}


def finite_median(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else None


def map_analysis(lmap: LocalizationMap) -> dict:
    """Keypoints and lifted (2D -> 3D) keypoints per reference image, and their ratio."""
    n_kp = np.array([len(lmap.features[n]) for n in lmap.names], float)
    n_lift = np.array([lmap.num_lifted(n) for n in lmap.names], float)
    return {
        "reference_images": len(lmap.names),
        "keypoints_per_image": round(float(n_kp.mean()), 1) if len(n_kp) else 0.0,
        "lifted_per_image": round(float(n_lift.mean()), 1) if len(n_lift) else 0.0,
        "lift_ratio": round(float(n_lift.sum() / max(n_kp.sum(), 1)), 4),
        "points3d": int(len(lmap.xyz)),
    }


def keypoint_3d_errors(lmap: LocalizationMap, views) -> np.ndarray:
    """3D error (m) of every lifted map keypoint against the depth map at its pixel.

    Args:
        views: dataset reference views (with depth maps) covering the map's images.
    Returns:
        (K,) float64 errors for keypoints whose pixel has a depth measurement.
    """
    by_name = {v.name: v for v in views}
    errs = []
    for n in lmap.names:
        v = by_name.get(n)
        if v is None or v.depth_path is None:
            continue
        rows = lmap.point_rows[n]
        sel = np.flatnonzero(rows >= 0)
        if not len(sel):
            continue
        depth = v.load_depth()
        kp = lmap.features[n].keypoints[sel].astype(np.float64)
        ij = np.rint(kp).astype(np.int64)
        H, W = depth.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        d = np.zeros(len(sel))
        d[inside] = depth[ij[inside, 1], ij[inside, 0]]
        ok = d > 0
        cam = lmap.cameras[n]
        pc = cam.unproject(kp[ok]) * d[ok, None]
        truth = lmap.poses[n].inverse().transform(pc)
        errs.append(np.linalg.norm(lmap.xyz[rows[sel[ok]]] - truth, axis=1))
    return np.concatenate(errs) if errs else np.zeros(0)


def frustum_overlap(lmap: LocalizationMap, ref: str, query_camera, query_pose: Pose) -> float:
    """Fraction of the reference's map points inside the query's frustum (no occlusion test)."""
    rows = lmap.point_rows[ref]
    rows = np.unique(rows[rows >= 0])
    if not len(rows):
        return 0.0
    uv, ok = query_camera.project(query_pose.transform(lmap.xyz[rows]))
    ok &= query_camera.in_image(uv)
    return float(ok.mean())


def retrieval_recall(results: list[QueryResult], lmap: LocalizationMap, queries, overlap_min: float) -> float | None:
    """% of queries with at least one retrieved reference overlapping them (ground truth needed)."""
    by_name = {q.name: q for q in queries}
    hits, n = 0, 0
    for r in results:
        q = by_name[r.name]
        if q.pose is None:
            continue
        n += 1
        hits += any(frustum_overlap(lmap, ref, q.camera, q.pose) >= overlap_min for ref, _ in r.retrieved)
    return round(100.0 * hits / n, 2) if n else None


# ---------------------------------------------------------------------------- degradation


def drop_keypoints(lmap: LocalizationMap, fraction: float, seed: int = 0) -> LocalizationMap:
    """Remove ``fraction`` of the lifted keypoints of every reference image (evenly per image)."""
    rng = np.random.default_rng(seed)
    rows = {}
    for n in lmap.names:
        r = lmap.point_rows[n].copy()
        lifted = np.flatnonzero(r >= 0)
        k = int(round(fraction * len(lifted)))
        r[rng.choice(lifted, k, replace=False)] = -1
        rows[n] = r
    return replace(lmap, point_rows=rows)


def shift_points(lmap: LocalizationMap, shift_m: float, seed: int = 0) -> LocalizationMap:
    """Shift every 3D point by shift_m along one axis: a third of the points each along x, y, z,
    with a random sign so that the map gains no net offset."""
    rng = np.random.default_rng(seed)
    P = len(lmap.xyz)
    axis = rng.permutation(np.arange(P) % 3)
    sign = rng.choice([-1.0, 1.0], P)
    xyz = lmap.xyz.copy()
    xyz[np.arange(P), axis] += sign * shift_m
    return replace(lmap, xyz=xyz)


# ---------------------------------------------------------------------------- maps


def build_method_map(method: str, dataset, out: Path, config: EvalConfig,
                     progress: bool = False, names: list[str] | None = None,
                     on_result=None, resume: bool = False) -> tuple[Path, float]:
    """Build one method's map into out/ (its stats.json beside it). Returns (map dir, seconds).

    names: the reference images to build from (the RIR methods); default all.
    on_result: limloc.build.build_map's per-image callback (LiDAR methods only).
    resume: a LiDAR map reuses the per-image results of an interrupted build of it.
    """
    t0 = time.perf_counter()
    if method in ("limloc", "no-hpr", *RIR_METHODS):
        from .build import BuildConfig, build_map
        from .visibility import VisibilityConfig

        cfg = BuildConfig(features=config.features)
        if method == "no-hpr":
            cfg = replace(cfg, visibility=VisibilityConfig(mode="none"))
        build_map(dataset, out, cfg, progress=progress, overwrite=True, names=names, on_result=on_result,
                  checkpoint=True, resume=resume)
    elif method in IMAGE_ONLY_METHODS:
        bcfg = config.baseline or BaselineConfig(features=config.features)
        if IMAGE_ONLY_METHODS[method] is not None:
            bcfg = replace(bcfg, triangulator=IMAGE_ONLY_METHODS[method])
        build_baseline_map(dataset, out, bcfg, overwrite=True, progress=progress)
    else:
        raise LimlocError(f"unknown method {method!r} (use {', '.join(METHODS)})")
    return out, time.perf_counter() - t0


def load_localization_map(map_dir: str | os.PathLike, dataset=None) -> LocalizationMap:
    """The map (:func:`limloc.mapio.load_map`'s checks) as the localizer reads it; with ``dataset``,
    also refused when it was not built from that dataset's references."""
    from .mapio import load_map

    lmap = LocalizationMap.from_reference_map(load_map(map_dir))
    if dataset is not None:
        check_map_matches_dataset(lmap, dataset, map_dir)
    return lmap


def check_map_matches_dataset(lmap, dataset, map_dir) -> None:
    """One-line error when the map was not built from this dataset (image names, cameras)."""
    refs = {v.name: v for v in dataset.references}
    missing = [n for n in lmap.names if n not in refs]
    if missing:
        raise LimlocError(f"{map_dir}: map image {missing[0]!r} is not a reference image of {dataset.root} "
                          f"({len(missing)} of {len(lmap.names)}): the map and the dataset do not belong together")
    for n in lmap.names:
        if lmap.cameras[n] != refs[n].camera:
            raise LimlocError(f"{map_dir}: image {n!r} has camera {lmap.cameras[n].to_json()} in the map but "
                              f"{refs[n].camera.to_json()} in {dataset.root}: the map and the dataset do not belong together")


# ---------------------------------------------------------------------------- running


@dataclass
class MethodRun:
    results: list[QueryResult]
    t: np.ndarray
    r: np.ndarray
    seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))


def run_queries(lmap: LocalizationMap, queries, qfeats: dict[str, Features], extract_s: dict[str, float],
                config: LocalizeConfig, localizer: Localizer | None = None, on_query=None) -> MethodRun:
    """Localize all queries with pre-extracted features; seconds include the extraction time.

    on_query: called as on_query(index, view, QueryResult) after each query.
    """
    loc = localizer or Localizer(lmap, config)
    results = []
    for i, q in enumerate(queries):
        results.append(loc.localize_features(q.name, qfeats[q.name], q.camera, q.pose))
        if on_query is not None:
            on_query(i, q, results[-1])
    est = {r.name: r.pose for r in results if r.pose is not None}
    t, r = pose_errors(est, {q.name: q.pose for q in queries})
    secs = np.array([res.seconds + extract_s[res.name] for res in results])
    return MethodRun(results, t, r, secs)


def inlier_ratio(results: list[QueryResult]) -> float | None:
    """Median over localized queries of PnP inliers / 2D-3D correspondences (of the pose kept)."""
    ratios = [res.inliers / res.correspondences for res in results if res.success and res.correspondences]
    return float(np.median(ratios)) if ratios else None


def summarize(run: MethodRun) -> dict:
    return {
        "recall": recall(run.t, run.r),
        "median_t_m": finite_median(run.t),
        "median_r_deg": finite_median(run.r),
        "localized": int(sum(res.success for res in run.results)),
        "inlier_ratio": inlier_ratio(run.results),
    }


def parse_features(features) -> list[str]:
    """``"sift,aliked"`` or ``["sift", "aliked"]`` -> ["sift", "aliked"] (order kept, duplicates dropped)."""
    items = features.split(",") if isinstance(features, str) else list(features)
    names = list(dict.fromkeys(str(f).strip() for f in items if str(f).strip()))
    if not names:
        raise LimlocError("no feature extractor given")
    bad = [f for f in names if f not in EXTRACTORS]
    if bad:
        raise LimlocError(f"unknown feature extractors {bad} (known: {', '.join(sorted(EXTRACTORS))})")
    return names


def method_key(method: str, feature: str, several: bool) -> str:
    """results.json key of a method: the method name, or ``<method>+<features>`` when several feature types run."""
    return f"{method}+{feature}" if several else method


def run_evaluation(dataset_path: str | os.PathLike, out: str | os.PathLike, methods=DEFAULT_METHODS,
                   config: EvalConfig = EvalConfig(), progress: bool = False, features=None,
                   degrade: bool | None = None, rerun=None, overwrite: bool = False, resume: bool = False) -> dict:
    """Build, localize and score every method for every feature type; write results.json, results.md, plots.

    Args:
        dataset_path: native dataset with query ground truth.
        out: output directory (maps under out/maps/<key>, runs under out/runs/<key>).
        methods: subset of METHODS.
        features: extractor name(s), a comma-separated string or a list (overrides config.features.name;
            the other settings of config.features apply to each). With one feature type the methods are
            keyed by name (``limloc``); with several, each method runs once per feature type, keyed
            ``<method>+<features>`` (``limloc+aliked``), in the order given. Every entry records its
            ``method`` and ``features``. Each feature type is matched with its own matcher
            (``config.localize.matcher``, ``auto`` by default), in the maps and for the queries.
        degrade: run the degradation study on the LiM-Loc map of the first feature type (overrides config.degrade).
        rerun: an open limloc.rerun_log.RerunLogger: records the first LiDAR method's build and
            its queries (the caller closes it).
        overwrite: replace an existing ``out``.
        resume: continue the interrupted evaluation of the same settings and data in
            ``OUT.partial/`` (:class:`limloc.atomic.Checkpoint`): its finished RIR report, maps (a LiDAR map
            also per image) and query runs are reused, so the results equal an uninterrupted run's.
    Returns:
        The results dict (the schema of results.json).

    Reference Image Reduction (limloc-rir, thin) runs once, with the first feature type, and every
    feature type builds those maps from the same kept images.

    Everything is written into ``OUT.partial/`` and renamed to ``out`` when complete; a failure or a
    kill leaves ``out`` as it was.
    """
    from .dataset import load_dataset

    names = check_evaluation(config, features)
    if degrade is not None:
        config = replace(config, degrade=degrade)
    methods = list(methods)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise LimlocError(f"unknown methods {bad} (use some of {', '.join(METHODS)})")
    ds = load_dataset(dataset_path)
    if not ds.queries:
        raise LimlocError(f"{ds.root}: no query images to evaluate")
    if not ds.has_query_gt:
        raise LimlocError(f"{ds.root / 'query' / 'extrinsics.json'}: evaluation needs ground-truth query poses")
    if config.reference_every > 1:
        refs = tuple(sorted(ds.references, key=lambda v: v.name)[:: config.reference_every])
        ds = replace(ds, references=refs)
    queries = sorted(ds.queries, key=lambda q: q.name)[: config.max_queries]
    out = check_output(out, overwrite)
    if resume and rerun is not None:
        raise LimlocError("a resumed evaluation cannot record its finished steps for rerun: drop --rerun or --resume")
    log = (lambda msg: print(msg, flush=True)) if progress else (lambda msg: None)
    state = Checkpoint(checkpoint_dir(out), evaluation_key(ds, queries, methods, names, config), resume, "evaluate")
    if state.done:
        log(f"resuming from {state.root}: {len(state.done)} steps finished")
    try:
        results = _evaluate(ds, queries, out, state, methods, names, config, progress, rerun, log)
    except BaseException:
        if not state.done and not any(state.root.glob(f"maps/*{CHECKPOINT_SUFFIX}/*.npz")):
            state.remove()  # nothing to resume from
        raise
    publish(state, out)
    return results


def _evaluate(ds, queries, out: Path, state: Checkpoint, methods, names, config, progress, rerun, log) -> dict:
    work = state.root
    several = len(names) > 1

    results: dict = {"dataset": str(ds.root), "queries": len(queries), "features": names, "methods": {}}
    subsets: dict[str, list[str]] = {}
    rir_s = 0.0
    if any(m in RIR_METHODS for m in methods):
        done = state.get("rir")
        if done is None:
            t0 = time.perf_counter()
            rir_features = replace(config.features, name=names[0])
            selection, _, report = reduce_views(ds.references, config.rir, feature_config=rir_features,
                                                progress=progress)
            rir_s = time.perf_counter() - t0
            write_json_atomic(work / "rir.json", report)
            state.mark("rir", {"seconds": rir_s, "kept": selection.kept_names})
            done = state.get("rir")
        else:
            report = json.loads((work / "rir.json").read_text())
        rir_s, kept = done["seconds"], done["kept"]
        subsets["limloc-rir"] = kept
        subsets["thin"] = thin_uniformly([v.name for v in ds.references], len(kept))
        results["rir"] = {k: report[k] for k in ("images", "kept_count", "kept_fraction", "cells", "pairs_matched")}
        results["rir"]["seconds"] = round(rir_s, 3)
        results["rir"]["features"] = names[0]
        log(f"RIR kept {report['kept_count']} of {report['images']} reference images ({rir_s:.1f} s)")
    runs: dict[str, MethodRun] = {}
    kp_errors: dict[str, np.ndarray] = {}
    maps: dict[str, LocalizationMap] = {}
    lidar = ("limloc", "no-hpr", *RIR_METHODS)
    recorded = next((m for m in methods if m in lidar), None) if rerun else None
    if recorded is not None:
        rerun.log_dataset_cloud(ds)
        recorded = method_key(recorded, names[0], several)
    fcfgs: dict[str, EvalConfig] = {}
    for fname in names:
        fcfg = feature_eval_config(config, fname)
        fcfgs[fname] = fcfg
        # Query features once per feature type, shared by every method (timed per query); not
        # extracted when every run needing them was finished before a resume.
        qfeats, extract_s = {}, {}
        wanted = config.degrade and fname == names[0]
        query_features = query_feature_config(fcfg.localize)  # the map's extraction, the query's keypoint limit
        if wanted or any(state.get(f"runs/{method_key(m, fname, several)}") is None for m in methods):
            for q in queries:
                t0 = time.perf_counter()
                qfeats[q.name] = extract_features(q.load_image(grayscale=True), query_features, what=str(q.image_path))
                extract_s[q.name] = time.perf_counter() - t0
            log(f"extracted {fname} features of {len(queries)} queries "
                f"(median {np.median(list(extract_s.values())):.2f} s per image)")
        for m in methods:
            key = method_key(m, fname, several)
            map_dir = out / "maps" / key  # where it will be once the evaluation is complete
            done = state.get(f"maps/{key}")
            if done is None:
                log(f"[{key}] building map")
                hook = rerun.on_build_result if key == recorded else None
                _, build_s = build_method_map(m, ds, work / "maps" / key, fcfg, progress, subsets.get(m), hook,
                                              resume=state.resuming)
                state.mark(f"maps/{key}", {"seconds": build_s})
            else:
                build_s = done["seconds"]
            map_s = build_s + rir_s if m == "limloc-rir" else build_s  # the reduction is part of building that map
            lmap = load_localization_map(work / "maps" / key)
            maps[key] = lmap
            log(f"[{key}] map: {len(lmap.names)} images, {len(lmap.xyz)} points ({map_s:.1f} s); localizing")
            loc = Localizer(lmap, fcfg.localize)
            done = state.get(f"runs/{key}")
            if done is None:
                run = run_queries(lmap, queries, qfeats, extract_s, fcfg.localize, loc,
                                  rerun.log_query_result if key == recorded else None)
                write_run(work / "runs" / key, _as_localization_run(run),
                          {"method": m, "features": fname, "matcher": loc.config.matcher.name, "map_dir": str(map_dir)})
                state.mark(f"runs/{key}", {"seconds": run.seconds.tolist(), "t": run.t.tolist(), "r": run.r.tolist()})
            else:
                run = read_method_run(work / "runs" / key, done)
            runs[key] = run
            analysis = map_analysis(lmap)
            entry = {
                "method": m,
                "features": fname,
                "matcher": loc.config.matcher.name,
                "match_precision": matcher_precision(loc.config.matcher),
                "match_adaptive": matcher_adaptive(loc.config.matcher),
                "match_first": loc.config.match_first,
                "query_max_keypoints": loc.config.query_max_keypoints,
                **summarize(run),
                "reference_images": analysis["reference_images"],
                "keypoints_per_image": analysis["keypoints_per_image"],
                "lifted_per_image": analysis["lifted_per_image"],
                "lift_ratio": analysis["lift_ratio"],
                "points3d": analysis["points3d"],
                "map_seconds": round(map_s, 3),
                "build_seconds": round(build_s, 3),
                "query_seconds_median": round(float(np.median(run.seconds)), 4),
                "extract_seconds_median": round(float(np.median(list(extract_s.values()))), 4),
                "retrieval_recall": retrieval_recall(run.results, lmap, queries, fcfg.overlap_min),
                "failures": _failure_counts(run.results),
                "map_dir": str(map_dir),
            }
            if m in IMAGE_ONLY_METHODS:
                entry["triangulator"] = json.loads((work / "maps" / key / "stats.json").read_text())["triangulator"]
            if ds.has_depth:
                e = keypoint_3d_errors(lmap, ds.references)
                kp_errors[key] = e
                entry["keypoint_error"] = {
                    "reference": "depth",
                    "count": int(len(e)),
                    "median_m": finite_median(e),
                    "pct_below": {f"{int(round(b * 100))}cm": round(100.0 * float(np.mean(e <= b)), 2) if len(e) else None
                                  for b in KEYPOINT_ERROR_BINS_M},
                }
            results["methods"][key] = entry
            log(f"[{key}] localized {entry['localized']}/{len(queries)}, median {entry['median_t_m']} m, "
                f"recall(5cm,5deg) {entry['recall']['5cm_5deg']}%")

        if config.degrade and fname == names[0]:
            base_m = "limloc" if "limloc" in methods else methods[0]
            base = method_key(base_m, fname, several)
            results["degrade"] = {"method": base,
                                  **degradation_study(maps[base], queries, qfeats, extract_s, fcfg, log)}

    (work / "results.json").write_text(json.dumps(results, indent=1))
    (work / "results.md").write_text(format_markdown(results))
    plot_recall(runs, work / "recall.png")
    plot_error_cdf(runs, work / "error_cdf.png")
    if kp_errors:
        plot_keypoint_error_cdf(kp_errors, work / "keypoint_error_cdf.png")
    return results


# ---------------------------------------------------------------------------- resuming


def evaluation_key(ds, queries, methods, features, config: EvalConfig) -> str:
    """Identity of an evaluation (:func:`limloc.atomic.run_key`): the settings, the dataset's images
    (:func:`limloc.dataset.view_stamps`) and cloud file; a resume continues only the same one."""
    from .dataset import file_stamp, view_stamps

    return run_key({"dataset": os.fspath(Path(ds.root).resolve()), "cloud": file_stamp(ds.cloud_path),
                    "methods": list(methods), "features": list(features), "config": repr(config),
                    "references": view_stamps(ds.references), "queries": view_stamps(queries)})


def publish(state: Checkpoint, out: Path) -> None:
    """The complete evaluation in ``state.root`` replaces ``out``."""
    state.finish()
    replace_directory(Path(state.root), out)


def read_method_run(run_dir: Path, done: dict) -> MethodRun:
    """A finished run as :func:`run_queries` returned it: the queries from its log.json, the pose
    errors and per-query times as the checkpoint recorded them (a pose read back from its
    quaternion is not bit-identical)."""
    per_query = json.loads((run_dir / "log.json").read_text())["per_query"]
    results = [QueryResult.from_json(d) for d in per_query]
    return MethodRun(results, np.asarray(done["t"], float), np.asarray(done["r"], float),
                     np.asarray(done["seconds"], float))


def check_evaluation(config: EvalConfig, features=None) -> list[str]:
    """The run's feature types (:func:`parse_features`; None: config.features.name), after the checks
    that need no data: each extractor available (a missing learned extra or weight file), each
    type's matcher possible, the LightGlue settings used by one of them. Raises LimlocError."""
    names = parse_features(features if features is not None else [config.features.name])
    for f in names:
        fcfg = replace(config.features, name=f)
        require_extractor(fcfg)
        resolve_matcher(feature_eval_config(config, f).localize.matcher, fcfg)
    check_matcher_settings(config, names)
    return names


def check_matcher_settings(config: EvalConfig, features) -> None:
    """Raise the one-line error of LightGlue settings (early stopping, pruning) that none of the
    run's feature types would use (each type matched by its own matcher, ``auto``)."""
    matcher = config.localize.matcher
    if not (matcher.name == "auto" and any(default_matcher(f) in GLUE_FEATURES for f in features)):
        resolve_matcher(matcher, replace(config.features, name=features[0]))


def feature_eval_config(config: EvalConfig, feature: str) -> EvalConfig:
    """config for one feature type: its extraction in every map, the baseline and the queries."""
    feats = replace(config.features, name=feature)
    matcher = config.localize.matcher
    if matcher.name == "auto" and default_matcher(feature) not in GLUE_FEATURES:
        # LightGlue's early stopping and pruning in a run of several feature types are the learned ones'
        # (check_matcher_settings refuses them in a run without one).
        matcher = replace(matcher, depth_confidence=None, width_confidence=None)
    if config.baseline is None:  # the image-only map is matched like the queries
        baseline = BaselineConfig(features=feats, matcher=matcher)
    else:
        baseline = replace(config.baseline, features=feats)
    return replace(config, features=feats, baseline=baseline,
                   localize=replace(config.localize, features=feats, matcher=matcher))


def degradation_study(lmap: LocalizationMap, queries, qfeats, extract_s, config: EvalConfig, log) -> dict:
    """Recall with keypoints removed and with 3D positions shifted (one localizer per variant)."""
    out = {"drop": {}, "shift": {}}
    for f in config.drop_fractions:
        dm = drop_keypoints(lmap, f, config.seed)
        run = run_queries(dm, queries, qfeats, extract_s, config.localize)
        out["drop"][f"{int(round(f * 100))}%"] = summarize(run)
        log(f"[degrade] -{f:.0%} keypoints: recall(5cm,5deg) {out['drop'][f'{int(round(f * 100))}%']['recall']['5cm_5deg']}%")
    for s in config.shifts_m:
        sm = shift_points(lmap, s, config.seed)
        run = run_queries(sm, queries, qfeats, extract_s, config.localize)
        out["shift"][f"{int(round(s * 100))}cm"] = summarize(run)
        log(f"[degrade] +{s * 100:.0f} cm shift: recall(5cm,5deg) {out['shift'][f'{int(round(s * 100))}cm']['recall']['5cm_5deg']}%")
    return out


def _failure_counts(results: list[QueryResult]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        if r.reason is not None:
            key = r.reason.split(" (")[0]
            out[key] = out.get(key, 0) + 1
    return out


def _as_localization_run(run: MethodRun):
    from .localize import LocalizationRun

    return LocalizationRun(run.results, {r.name: r.pose for r in run.results if r.pose is not None})


# ---------------------------------------------------------------------------- reports


def _fmt(x, nd=1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def _threshold_label(key: str) -> str:
    t, d = key.split("_")
    t = f"{float(t[:-2]) / 100:.2f}m" if t.endswith("cm") else f"{float(t[:-1]):.1f}m"
    return f"{t}/{d[:-3]}°"


def _map_time(e: dict) -> str:
    """Map time, split into build + reduction where a reduction ran first."""
    build = e.get("build_seconds", e["map_seconds"])
    if e["map_seconds"] - build > 0.05:
        return f"{e['map_seconds']:.1f} ({build:.1f} + RIR {e['map_seconds'] - build:.1f})"
    return f"{e['map_seconds']:.1f}"


def image_only_strength(entry: dict) -> tuple[float, float]:
    """Sort key, larger is stronger: mean recall over THRESHOLDS, then the smaller median translation error."""
    mean = float(np.mean([entry["recall"][k] for k, _, _ in THRESHOLDS]))
    return mean, -(entry["median_t_m"] if entry["median_t_m"] is not None else np.inf)


def image_only_verdict(results: dict) -> str | None:
    """One sentence naming the stronger of the image-only maps (per feature type), when several ran."""
    # One entry per (feature, triangulator); the method naming its triangulator wins over plain image-only.
    groups: dict[str, dict[str, tuple[str, dict]]] = {}
    for key, e in results["methods"].items():
        if e.get("method") in IMAGE_ONLY_METHODS and e.get("triangulator"):
            per = groups.setdefault(e["features"], {})
            if e["triangulator"] not in per or IMAGE_ONLY_METHODS[e["method"]] is not None:
                per[e["triangulator"]] = (key, e)
    parts = []
    for feature, per in groups.items():
        entries = list(per.values())
        if len(entries) < 2:
            continue
        key, best = max(entries, key=lambda ke: image_only_strength(ke[1]))
        def said(e):
            t = "-" if e["median_t_m"] is None else f"{100 * e['median_t_m']:.2f} cm"
            return f"{image_only_strength(e)[0]:.1f} % (median {t})"

        others = ", ".join(f"{k} {said(e)}" for k, e in entries if k != key)
        parts.append(f"{key} ({best.get('triangulator')}) is the stronger image-only map for {feature}: mean recall "
                     f"over the thresholds {said(best)} against {others}.")
    return " ".join(parts) or None


def format_markdown(results: dict) -> str:
    keys = [k for k, _, _ in THRESHOLDS]
    lines = [f"# Evaluation: {results['dataset']}", "", f"{results['queries']} queries.", ""]
    verdict = image_only_verdict(results)
    if verdict:
        lines += [verdict, ""]
    if "rir" in results:
        r = results["rir"]
        lines += [f"Reference Image Reduction kept {r['kept_count']} of {r['images']} reference images "
                  f"({100 * r['kept_fraction']:.1f} %) in {r['seconds']:.1f} s; `thin` keeps as many, evenly spaced.", ""]
    lines += [
             "## Localization recall (%)", "",
             "| Method | " + " | ".join(_threshold_label(k) for k in keys)
             + " | median t (cm) | median r (°) | localized | inlier ratio (%) |",
             "|---" * (len(keys) + 5) + "|"]
    for m, e in results["methods"].items():
        mt = None if e["median_t_m"] is None else 100 * e["median_t_m"]
        label = m if "+" in m else f"{m} ({e['features']})"
        lines.append(f"| {label} | " + " | ".join(_fmt(e["recall"][k]) for k in keys)
                     + f" | {_fmt(mt, 2)} | {_fmt(e['median_r_deg'], 2)} | {e['localized']}/{results['queries']} | "
                     f"{_fmt(None if e.get('inlier_ratio') is None else 100 * e['inlier_ratio'])} |")
    lines += ["", "## Reference maps", "",
              "| Method | Reference images | 2D keypoints | 2D→3D keypoints | 2D→3D ratio (%) | 3D points | map time (s) | query time median (s) | retrieval recall (%) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for m, e in results["methods"].items():
        lines.append(f"| {m} | {e['reference_images']} | {e['keypoints_per_image']:.0f} | {e['lifted_per_image']:.0f} | "
                     f"{100 * e['lift_ratio']:.1f} | {e['points3d']} | {_map_time(e)} | "
                     f"{e['query_seconds_median']:.3f} | {_fmt(e['retrieval_recall'])} |")
    ke = {m: e["keypoint_error"] for m, e in results["methods"].items() if "keypoint_error" in e}
    if ke:
        bins = list(next(iter(ke.values()))["pct_below"])
        lines += ["", "## 3D error of map keypoints vs depth at the same pixel (% of keypoints below)", "",
                  "| Method | keypoints | median (cm) | " + " | ".join(f"≤ {b}" for b in bins) + " |",
                  "|---" * (len(bins) + 3) + "|"]
        for m, k in ke.items():
            med = None if k["median_m"] is None else 100 * k["median_m"]
            lines.append(f"| {m} | {k['count']} | {_fmt(med, 2)} | " + " | ".join(_fmt(k["pct_below"][b]) for b in bins) + " |")
    if "degrade" in results:
        d = results["degrade"]
        lines += ["", f"## Degraded {d['method']} map: recall (%)", "",
                  "| Variant | " + " | ".join(_threshold_label(k) for k in keys) + " |",
                  "|---" * (len(keys) + 1) + "|"]
        base = results["methods"].get(d["method"])
        if base:
            lines.append("| original | " + " | ".join(_fmt(base["recall"][k]) for k in keys) + " |")
        for kind, sign in (("drop", "-"), ("shift", "+")):
            for name, s in d[kind].items():
                label = f"{sign}{name} keypoints" if kind == "drop" else f"{sign}{name} shift"
                lines.append(f"| {label} | " + " | ".join(_fmt(s["recall"][k]) for k in keys) + " |")
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_recall(runs: dict[str, MethodRun], path: Path) -> None:
    """Recall vs translation threshold (rotation bounded by 1 deg and by 10 deg), one curve per method."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ts = np.logspace(-3, 0, 200)
    for ax, rdeg in zip(axes, (1.0, 10.0)):
        for m, run in runs.items():
            n = max(len(run.t), 1)
            ax.plot(ts * 100, [100.0 * np.sum((run.t <= t) & (run.r <= rdeg)) / n for t in ts], label=m)
        ax.set_xscale("log")
        ax.set_xlabel("translation threshold (cm)")
        ax.set_ylabel("recall (%)")
        ax.set_title(f"rotation ≤ {rdeg:g}°")
        ax.set_ylim(0, 100)
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_error_cdf(runs: dict[str, MethodRun], path: Path) -> None:
    """Cumulative distribution of translation and rotation errors (unlocalized never reach 100%)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, attr, xlabel, scale in ((axes[0], "t", "translation error (cm)", 100.0), (axes[1], "r", "rotation error (°)", 1.0)):
        for m, run in runs.items():
            e = np.sort(getattr(run, attr)) * scale
            n = max(len(e), 1)
            fin = np.isfinite(e)
            ax.step(e[fin], 100.0 * np.arange(1, fin.sum() + 1) / n, where="post", label=m)
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("queries (%)")
        ax.set_ylim(0, 100)
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_keypoint_error_cdf(errors: dict[str, np.ndarray], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for m, e in errors.items():
        if len(e):
            e = np.sort(e) * 100
            ax.plot(e, 100.0 * np.arange(1, len(e) + 1) / len(e), label=m)
    ax.set_xscale("log")
    ax.set_xlabel("3D keypoint error vs depth (cm)")
    ax.set_ylabel("keypoints (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
