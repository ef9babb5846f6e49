"""The LiM-Loc map builder (paper sections 3.2-3.3): LiDAR cloud + posed images -> hloc-format map.

Each reference image runs the stage runner (:func:`limloc.stages.run_reference`: features,
visibility, virtual image, lift, refinement, fates, ground truth), in this process, in worker
processes or on a dask cluster (:mod:`limloc.executors`). :func:`build_map` then gives each cloud
point hit by at least one keypoint one Point3D (its exact LiDAR coordinates and colour, or the
refined points merged, :func:`merge_points`; every hitting keypoint of every image is in its
track), writes the map with :mod:`limloc.mapio` and a ``stats.json`` whose per-image entries
(:func:`limloc.stages.image_counters`) are the numbers the viewer shows.

A dataset whose cloud is a tile store is read by frustum (:mod:`limloc.tiled`): each image reads
only the tiles its camera sees, and the map is the one the store read whole gives.

Results are merged in reference order, so the map does not depend on how the build was run.
``checkpoint`` / ``resume`` keep finished per-image results in ``OUT.partial/``; the map itself is
written to a temporary sibling and renamed when complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .atomic import check_output, write_json_atomic
from .errors import LimlocError
from .executors import (EXECUTORS, ResultStore, build_key, check_run_options, checkpoint_dir, connect_dask,
                        image_key, make_runner, remove_empty_checkpoint, start_workers)
from .fates import FATES
from .features import Features
from .geometry import local_origin, pose_in_local
from .heap import keep_heap
from .lift import REASONS
from .rows import unique_rows
from .stages import (GT_TOL, GT_TOL_LOOSE, BuildConfig, ImageResult, cloud_points, image_counters,
                     process_reference_image, ratio, resolve_config, resolve_spacing, run_reference, spacing_summary)
from .tiled import TiledCloud, read_by_tiles, resolve_tiled

LIFT_ERROR_THRESHOLDS = (0.01, 0.03, 0.10)
# Refined points of one cloud point closer than this are one physical point (merge_points).
MERGE_TOL_M = 0.002

__all__ = [
    "EXECUTORS", "BuildConfig", "ImageResult", "build_map", "check_run_options", "checkpoint_dir", "compact_points",
    "format_stats", "lift_error_summary", "merge_points", "process_reference_image", "resolve_spacing",
    "run_reference", "summarize",
]


def compact_points(point_idx: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Cloud indices per keypoint -> (used (P,) sorted cloud indices, {name: (N,) index into used or -1})."""
    hits = [i[i >= 0] for i in point_idx.values()]
    used = np.unique(np.concatenate(hits)) if hits else np.zeros(0, np.int64)
    out = {}
    for name, idx in point_idx.items():
        c = np.full(len(idx), -1, np.int64)
        c[idx >= 0] = np.searchsorted(used, idx[idx >= 0])
        out[name] = c
    return used.astype(np.int64), out


def merge_points(results: Sequence[ImageResult], cloud_xyz, tol: float = MERGE_TOL_M,
                 origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The map's 3D points from per-image lifts.

    Without refined points (ImageResult.xyz None) a Point3D is a cloud point, and every keypoint
    that took it is in its track. With refined points, keypoints that took the same cloud point
    share a Point3D only when their refined points fall in the same tol-sized cell (the same
    physical point seen twice, e.g. one corner in two images); the Point3D is their mean. The
    cells are counted from ``origin`` (the build's local origin), so a shifted frame merges alike.

    The points are numbered in the order of their first keypoint (results in order, then
    keypoints), not by cloud index: the map of a cloud does not depend on the order of its points
    (a tile store holds them tile by tile).

    Returns:
        (points_xyz (P, 3) float64, source (P,) int64 cloud index each came from,
        {name: (N,) int64 index into points_xyz or -1}).
    """
    if all(r.xyz is None for r in results):
        used, pok = compact_points({r.name: r.point_idx for r in results})
        used, pok = _by_first_use(used, pok, results)
        return cloud_points(cloud_xyz, used), used, pok
    if not tol > 0:
        raise LimlocError(f"merge tolerance must be > 0, got {tol}")
    keys, pts = [], []
    for r in results:
        hit = r.point_idx >= 0
        p = r.points(cloud_xyz).astype(np.float64)
        cell = np.floor((p - (0.0 if origin is None else origin)) / tol).astype(np.int64)
        keys.append(np.column_stack([r.point_idx[hit], cell]))
        pts.append(p)
    allk = np.concatenate(keys) if keys else np.zeros((0, 4), np.int64)
    allp = np.concatenate(pts) if pts else np.zeros((0, 3))
    uniq, inv = unique_rows(allk)
    count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    xyz = np.stack([np.bincount(inv, allp[:, a], minlength=len(uniq)) for a in range(3)], axis=1) / count[:, None]
    pok, start = {}, 0
    for r, k in zip(results, keys):
        c = np.full(len(r.point_idx), -1, np.int64)
        c[r.point_idx >= 0] = inv[start:start + len(k)]
        pok[r.name] = c
        start += len(k)
    order, pok = _by_first_use(np.arange(len(uniq)), pok, results)
    return xyz[order], uniq[order, 0].astype(np.int64), pok


def _by_first_use(values: np.ndarray, pok: dict[str, np.ndarray], results) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(values, pok) renumbered so that the points come in the order of their first keypoint
    (results in order, then keypoints): (values in that order, {name: (N,) new index or -1})."""
    seen = np.concatenate([np.zeros(0, np.int64)] + [pok[r.name][pok[r.name] >= 0] for r in results])
    uniq, first = np.unique(seen, return_index=True)
    order = uniq[np.argsort(first)]  # old index of each new one
    new = np.empty(len(values), np.int64)
    new[order] = np.arange(len(order))
    return values[order], {name: np.where(c >= 0, new[np.maximum(c, 0)], -1) for name, c in pok.items()}


def summarize(results: Sequence[ImageResult], points3d: int, seconds: float, config: BuildConfig) -> dict:
    """The stats.json content (see the module docstring and build_map)."""
    from .mapio import MAP_FORMAT_VERSION

    images = {r.name: {**image_counters(r), "seconds": r.seconds, "timings": dict(r.timings)} for r in results}
    n_kp = sum(len(r.point_idx) for r in results)
    n_lift = sum(r.lifted for r in results)
    reasons = np.concatenate([r.reason for r in results]) if results else np.zeros(0, np.uint8)
    timings: dict[str, float] = {}
    for r in results:
        for k, v in r.timings.items():
            timings[k] = timings.get(k, 0.0) + v
    stats = {
        "format_version": MAP_FORMAT_VERSION,
        "images": images,
        "totals": {
            "images": len(results),
            "keypoints": n_kp,
            "lifted": n_lift,
            "lift_ratio": ratio(n_lift, n_kp) or 0.0,
            "points3D": int(points3d),
            "seconds": seconds,
        },
        "lift_reasons": {name: int((reasons == code).sum()) for code, name in REASONS.items()},
        "fates": {f.key: sum(r.fate_counts[f.key] for r in results) for f in FATES},
        "timings": timings,
        "config": config.to_dict(),
    }
    gt = [r for r in results if r.vis_counts is not None]
    if gt and len(gt) == len(results):
        vis = {}
        for key, suffix in (("strict", ""), ("loose", "_loose")):
            tp, fp, fn = (sum(r.vis_counts[key][i] for r in gt) for i in range(3))
            vis["precision" + suffix] = ratio(tp, tp + fp)
            vis["recall" + suffix] = ratio(tp, tp + fn)
        vis["tolerance"] = {"strict": list(GT_TOL), "loose": list(GT_TOL_LOOSE)}
        stats["visibility"] = vis
        err = np.concatenate([r.lift_errors for r in gt])
        stats["lift_error_m"] = lift_error_summary(err)
    return stats


def lift_error_summary(err: np.ndarray) -> dict:
    """{count, median, p90, frac_below_<t>} of (K,) errors in metres (None values when K = 0)."""
    out = {"count": int(len(err))}
    out["median"] = float(np.median(err)) if len(err) else None
    out["p90"] = float(np.percentile(err, 90)) if len(err) else None
    for t in LIFT_ERROR_THRESHOLDS:
        out[f"frac_below_{t:.2f}"] = float((err < t).mean()) if len(err) else None
    return out


def build_map(
    dataset,
    out_dir: str | os.PathLike,
    config: BuildConfig = BuildConfig(),
    progress: bool = True,
    overwrite: bool = False,
    names: Sequence[str] | None = None,
    workers: int = 1,
    executor: str = "local",
    scheduler: str | None = None,
    checkpoint: bool = False,
    resume: bool = False,
    on_result=None,
    extra_stats: dict | None = None,
    tiled: bool | None = None,
    lifted: dict | None = None,
) -> dict:
    """Build a LiM-Loc map of the dataset's reference images into ``out_dir``.

    The per-image work (:func:`limloc.stages.run_reference`) runs in this process (workers=1), in
    ``workers`` local processes, or on a dask cluster; results are merged in reference order, so
    the map does not depend on how it was run.

    Args:
        dataset: a limloc.dataset.Dataset.
        names: build from these reference images only (default: all).
        progress: tqdm progress bar on stderr.
        workers: local worker processes (executor "local"); 1 runs in this process.
        executor: "local" or "dask" (then ``scheduler`` is the address of a dask.distributed
            scheduler; its workers must see the dataset directory at the same path).
        checkpoint: keep each finished per-image result in ``OUT.partial/`` (:func:`checkpoint_dir`)
            until the map is complete, so that an interrupted build can be resumed.
        resume: reuse the results in ``OUT.partial/`` that match this build (same config, cloud,
            pose and image); implies checkpoint.
        on_result: called as ``on_result(index, view, result, stages)`` in reference
            order with the ImageResult (descriptors included) and its limloc.stages.ReferenceStages
            (frustum columns and shelled points dropped in worker processes); None for results
            reused from a checkpoint.
        extra_stats: more top-level entries for stats.json (e.g. ``pose_refinement``).
        tiled: read the cloud by frustum from the dataset's tile store (limloc.tiled; the same
            map as reading it whole); False: read the whole cloud into memory; None: by frustum
            when the dataset's cloud is a tile store of at least limloc.tiled.TILED_MIN_POINTS.
        lifted: {limloc.executors.image_key: ImageResult} made by this build's stage at some
            images' poses already (limloc.pose_refine.Refinement.results); an image whose key is
            among them takes that result instead of being lifted again. Their key covers the
            config, cloud, ground-truth switch, camera, pose and image bytes; a cloud run in a local
            frame (far from the origin) never takes them (they were made in the dataset's frame).
    Returns:
        The stats dict, also written to out_dir/stats.json: ``images`` {name: {keypoints, lifted,
        lift_ratio, visible_points, frustum_points, fates {key: count}, seconds, timings (seconds per
        step); with reference depth visibility {precision, recall} and lift_error_m {count, median}}},
        ``fates`` {key: count} over all images,
        ``totals`` {images, keypoints, lifted, lift_ratio, points3D, seconds}, ``lift_reasons``,
        ``timings`` (seconds per step, summed), ``config`` (with ``virtual_image.spacing`` the
        spacing used), ``virtual_image`` (:func:`limloc.stages.spacing_summary`: spacing in
        metres, None without splatting, spacing_estimated, spacing_mode, local_spacing), ``run``
        {executor, workers, reused (images taken from the checkpoint),
        computed}; with reference depth also ``visibility`` {precision, recall, precision_loose,
        recall_loose} and ``lift_error_m`` {count, median,
        p90, frac_below_0.01/0.03/0.10}.
    """
    t0 = time.perf_counter()
    check_run_options(workers, executor, scheduler)
    keep_heap()  # this process runs the images itself (workers=1) and prepares the cloud
    views = list(dataset.references) if names is None else [dataset.reference(n) for n in names]
    if not views:
        raise LimlocError(f"{dataset.root}: no reference images to build a map from")
    out = check_output(out_dir, overwrite)
    tiled = read_by_tiles(dataset.cloud_path, {None: "auto", True: "tiles", False: "memory"}[tiled])
    if len(views) > 1:
        start_workers(workers, executor)  # their imports overlap the cloud's loading below
    # Connect before loading anything: an unreachable scheduler fails at once.
    client = connect_dask(scheduler) if executor == "dask" else None
    try:
        return _build(dataset, views, out, config, progress, overwrite, workers, executor, client, checkpoint,
                      resume, on_result, t0, extra_stats or {}, tiled, lifted or {})
    except LimlocError as e:
        kept = remove_empty_checkpoint(out)  # nothing to resume from: leave nothing behind
        if kept:  # say what stays behind, and why
            raise LimlocError(f"{e}; {kept} finished images kept in {checkpoint_dir(out)} for --resume") from e
        raise
    except BaseException:
        remove_empty_checkpoint(out)
        raise
    finally:
        if client is not None:
            client.close()


def measures_ground_truth(views) -> bool:
    """Whether a build of these reference views measures ground truth: every one has a depth map."""
    return all(v.depth_path is not None for v in views)


def _build(dataset, views, out, config, progress, overwrite, workers, executor, client, checkpoint, resume,
           on_result, t0, extra_stats, tiled, lifted) -> dict:
    from tqdm import tqdm

    from .mapio import MapWriter

    with_gt = measures_ground_truth(views)
    results: list[ImageResult] = []
    with MapWriter(out, overwrite) as writer:
        t_cloud = time.perf_counter()
        resolved: dict = {}  # whether the spacing came from limloc.cache
        if tiled:
            # Read by frustum: only the tiles a reference camera sees are in memory at a time.
            cloud = TiledCloud(dataset.cloud_path)
            origin = cloud.local_origin()
            config, spacing, estimated = resolve_tiled(cloud, config, writer.tmp, resolved)
            xyz = cloud
            xyz_run = cloud.with_run_frame(origin, spacing)
            stage_spacing = None  # the tiled cloud carries it
        else:
            cloud = dataset.cloud
            xyz = cloud.xyz
            # The stages run relative to a local origin (zero unless the cloud is far from the
            # frame's origin); results come back to the dataset's frame in the loop below.
            origin = local_origin(xyz)
            xyz_run = xyz - origin if origin.any() else xyz
            # Once per cloud; the stats record the spacing used.
            config, spacing, estimated = resolve_config(config, xyz, resolved)
            stage_spacing = spacing
        t_cloud = time.perf_counter() - t_cloud
        far = bool(origin.any())
        views_run = [replace(v, pose=pose_in_local(v.pose, origin)) for v in views] if far else views
        store = keys = None
        cached = [False] * len(views)
        lifted = {} if far else lifted
        if checkpoint or resume or lifted:
            key = build_key(config, xyz, with_gt)
            keys = [image_key(key, v, with_gt) for v in views]
        if checkpoint or resume:
            store = ResultStore(checkpoint_dir(out), keep=resume)
            cached = [resume and store.has(k) for k in keys]
        given = [bool(lifted) and not cached[i] and keys[i] in lifted for i in range(len(views))]
        todo = [i for i in range(len(views)) if not cached[i] and not given[i]]
        keep_stages = on_result is not None
        reused = 0
        if resume and progress:
            print(f"build-map: reusing {sum(cached)} of {len(views)} images from {store.root}", file=sys.stderr)

        def on_done(j: int, stages) -> None:
            if store is not None:
                store.save(keys[todo[j]], stages[0])

        runner = make_runner(workers, client, len(todo), (xyz_run, config, with_gt, stage_spacing, keep_stages),
                             writer.tmp)
        with contextlib.ExitStack() as stack:
            if runner is not None:
                stack.callback(runner.close)
            computed = runner.run([views_run[i] for i in todo], on_done) if runner is not None else iter(())
            bar = stack.enter_context(tqdm(total=len(views), desc="build-map", unit="img", file=sys.stderr,
                                           disable=not progress))
            for i, view in enumerate(views):
                stages = None
                if given[i]:
                    r = lifted[keys[i]]
                elif cached[i]:
                    r = store.load(keys[i], view.name)
                    if r is None:  # unreadable: compute it here
                        stages = run_reference(views_run[i], xyz_run, config, with_gt, stage_spacing)
                        r = stages.result()
                        store.save(keys[i], r)
                    else:
                        reused += 1
                else:
                    j, (r, stages) = next(computed)
                    assert todo[j] == i, "results must arrive in reference order"
                if far and r.xyz is not None:
                    r = replace(r, xyz=r.xyz + origin)
                writer.add_features(r.name, r.features)
                if on_result is not None:
                    on_result(i, view, r, stages)
                # Keep the result without its descriptors: they are in the h5 file now.
                results.append(_slim(r))
                bar.update()
            if runner is not None:
                runner.close(wait=False)  # every result is in: no need to wait for the workers to exit
        points, used, pok = merge_points(results, xyz, origin=origin)
        spacing_file = spacing if tiled and isinstance(spacing, str) else None  # the build's, not the map's
        colors = cloud.colors(used) if tiled else (cloud.rgb[used] if cloud.rgb is not None else None)
        t_write = time.perf_counter()
        stats = summarize(results, len(used), t_write - t0, config)
        stats["virtual_image"] = spacing_summary(config.virtual_image, spacing, estimated,
                                                 xyz.tile_slices() if spacing_file else None)
        stats["cloud_access"] = "tiles" if tiled else "memory"
        stats["timings"]["cloud"] = t_cloud  # reading the cloud (or its tiles' index) and its spacing
        stats["local_origin"] = origin.tolist()
        stats["run"] = {"executor": executor, "workers": runner.workers if runner is not None else 0,
                        "reused": reused, "computed": len(views) - reused - sum(given),
                        "lifted_before": sum(given), "spacing_cached": resolved["spacing_cached"]}
        if getattr(runner, "placed", None):  # dask, or local workers on a tile store: which ran which image
            by_worker: dict[str, list[str]] = {}
            for j, address in sorted(runner.placed.items()):
                by_worker.setdefault(address, []).append(views[todo[j]].name)
            stats["run"]["dask_workers" if executor == "dask" else "local_workers"] = by_worker
        if getattr(runner, "tile_reads", None):  # a tiled cloud on workers: the tiles they decoded
            stats["run"]["tile_reads"] = int(sum(runner.tile_reads.values()))
        stats.update(extra_stats)
        if spacing_file:
            del spacing
            Path(spacing_file).unlink(missing_ok=True)
        writer.finish(views, points, pok, colors, {"stats.json": json.dumps(stats, indent=1)})
    # Now that the map is in place, record the full time including writing (atomic replace).
    stats["timings"]["write"] = time.perf_counter() - t_write
    stats["totals"]["seconds"] = time.perf_counter() - t0
    write_json_atomic(out / "stats.json", stats)
    if store is not None:
        store.remove()
    return stats


def _slim(r: ImageResult) -> ImageResult:
    f = r.features
    empty = Features(f.keypoints, np.zeros((len(f), 0), np.float32), f.scores, f.image_size)
    return replace(r, features=empty)


def read_map_stats(map_dir: str | os.PathLike) -> tuple[dict, BuildConfig]:
    """A LiM-Loc map's stats.json and the BuildConfig it records (what the viewer opens with).

    Raises LimlocError naming the file when it is missing, malformed, or has no per-image entries
    or config (an image-only map, say).
    """
    from .dataset import read_json

    path = Path(map_dir) / "stats.json"
    if not path.is_file():
        raise LimlocError(f"{path}: not found (a LiM-Loc map records its build in stats.json)")
    stats = read_json(path, "a map's stats object")
    if not isinstance(stats.get("images"), dict) or "config" not in stats:
        raise LimlocError(f"{path}: not a LiM-Loc map's stats (no per-image entries or config)")
    return stats, BuildConfig.from_dict(stats["config"], f"{path}: config")


def format_stats(stats: dict) -> str:
    """A short human summary of build stats."""
    t = stats["totals"]
    lines = [
        f"images      {t['images']}",
        f"keypoints   {t['keypoints']:,}",
        f"lifted      {t['lifted']:,} ({100 * t['lift_ratio']:.1f} %)",
        f"points3D    {t['points3D']:,}",
        f"seconds     {t['seconds']:.1f} ({t['seconds'] / max(t['images'], 1):.2f} per image)",
    ]
    v = stats.get("visibility")
    if v:
        f = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
        lines.append(
            f"visibility  precision {f(v['precision'])}, recall {f(v['recall'])} "
            f"(loose: {f(v['precision_loose'])}, {f(v['recall_loose'])})"
        )
    e = stats.get("lift_error_m")
    if e and e["count"]:
        lines.append(
            f"lift error  median {100 * e['median']:.2f} cm, p90 {100 * e['p90']:.2f} cm, "
            f"< 1/3/10 cm: {100 * e['frac_below_0.01']:.1f} / {100 * e['frac_below_0.03']:.1f} / "
            f"{100 * e['frac_below_0.10']:.1f} %"
        )
    return "\n".join(lines)
