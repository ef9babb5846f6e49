"""Learned features on a CPU: what each speed step of the query loop buys, and what it costs in recall.

    python benchmarks/learned_speed.py --eval OUT --data DATASET [--features aliked,disk,xfeat,sift]
        [--queries 10] [--variants LABEL,...] [--json benchmarks/results/learned_speed.json]

OUT is a finished ``limloc evaluate DATASET OUT --methods limloc --features ...`` (its maps are
reused: ``OUT/maps/limloc+<features>``). For the first N queries (by name) of DATASET, each
feature type is localized with the query loop's settings changed one at a time, from the loop as
it was (one torch thread, float32, every retrieved reference matched) to today's defaults:

- threads: torch's intra-op threads (``torch.set_num_threads``);
- precision: the learned matchers' arithmetic (bfloat16 autocast where the CPU has it natively);
- match_first: how many best-retrieved references are matched before the first pose;
- nearest_refs: how many matched references nearest to the first pose give the second;
- depth/width: LightGlue's early stopping and point pruning at limloc's defaults, at the
  checkpoints' reference settings, or off (their gain); early stopping at a given depth confidence
  and pruning at a given width confidence;
- query keypoints: the query's strongest N keypoints against the map's (``query_max_keypoints``;
  the variants before today's defaults extract the map's count).

Per variant: median matching and total seconds per query (extraction included, at the variant's
threads), localized count and recall at (5 cm, 5 deg) and (10 cm, 10 deg) against the dataset's
ground truth. Two more measurements answer the issue's other candidates: one query against its
top-3 references as one LightGlue batch (which needs pruning off: kornia runs pruning pairs one by
one) against three single pairs with pruning, and the share of a pair's time that its reference
side alone costs before the first layer (input projection and positional encoding, cacheable).
Wall-clock times on this machine, with the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import write_report  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from limloc.evaluate import load_localization_map, pose_errors, recall  # noqa: E402
from limloc.features import extract_features  # noqa: E402
from limloc.localize import LocalizeConfig, Localizer, map_feature_config  # noqa: E402
from limloc.matching import GLUE_FEATURES, MatcherConfig  # noqa: E402


def variants(learned: bool, cpus: int) -> list[tuple[str, dict]]:
    """(label, settings) from the loop as it was to today's defaults, then single changes."""
    if not learned:  # nn matching is numpy; torch's threads do not matter
        return [("all 10 (default)", dict(threads=cpus, match_first=0)),
                ("match_first 3", dict(threads=cpus, match_first=3))]
    before = dict(threads=1, precision="float32", match_first=0, adaptive="reference", query_keypoints=0)
    steps = dict(threads=cpus, precision="bfloat16", match_first=3, adaptive="reference", query_keypoints=0)
    today = dict(threads=cpus, precision="auto", match_first=3, adaptive="default", query_keypoints=None)
    return [
        ("before: 1 thread, float32, all 10 matched, reference depth/width", before),
        (f"{cpus} threads", {**before, "threads": cpus}),
        (f"{cpus} threads, bfloat16", {**before, "threads": cpus, "precision": "bfloat16"}),
        (f"{cpus} threads, bfloat16, match_first 3", steps),
        ("today's defaults (precision auto, depth/width of GLUE_DEFAULTS)", today),
        ("today's, match_first 5", {**today, "match_first": 5}),
        ("today's, all 10 matched", {**today, "match_first": 0}),
        ("today's, depth/width off", {**today, "adaptive": "off"}),
        # Fewer pairs once retrieval is confident: the first pose from the best reference alone (or two),
        # the second from the two nearest to it instead of three.
        ("today's, match_first 1, nearest_refs 2", {**today, "match_first": 1, "nearest_refs": 2}),
        ("today's, match_first 2, nearest_refs 2", {**today, "match_first": 2, "nearest_refs": 2}),
        # LightGlue's early stopping where the default has none (XFeat's LighterGlue): the same pairs,
        # fewer layers on the easy ones.
        ("today's, early stop at depth 0.95", {**today, "depth": 0.95}),
        ("today's, early stop at depth 0.9", {**today, "depth": 0.9}),
        ("today's, early stop at depth 0.95, match_first 1, nearest_refs 2",
         {**today, "depth": 0.95, "match_first": 1, "nearest_refs": 2}),
        # Earlier stopping and more pruning for ALIKED / DISK (defaults 0.9 / 0.99): a pair at 2,048
        # keypoints each 1.01 -> 0.71 s (ALIKED), 0.95 -> 0.51 s (DISK) at depth 0.8, width 0.95.
        *[(f"today's, query keypoints {q}, early stop at depth {d}, pruning at width {w}",
           {**today, "query_keypoints": 0 if q == "the map's" else q, "depth": d, "width": w})
          for q in ("the map's", 1024) for d, w in ((0.85, 0.99), (0.8, 0.99), (0.8, 0.95))],
        # The query's strongest keypoints against the map's (a pair's cost follows both counts).
        ("today's, query keypoints the map's", {**today, "query_keypoints": 0}),
        *[(f"today's, query keypoints {n}", {**today, "query_keypoints": n}) for n in (512, 768, 1024, 1536)],
    ]


def run_variant(lmap, fcfg, queries, images, settings: dict) -> dict:
    import torch

    from limloc.learned import GLUE_REFERENCE

    torch.set_num_threads(settings["threads"])
    matcher = MatcherConfig(precision=settings.get("precision", "auto"))
    adaptive = settings.get("adaptive", "default")
    if adaptive == "off":
        matcher = replace(matcher, depth_confidence=-1.0, width_confidence=-1.0)
    elif adaptive == "reference" and fcfg.name in GLUE_REFERENCE:
        matcher = replace(matcher, **GLUE_REFERENCE[fcfg.name])
    if "depth" in settings:
        matcher = replace(matcher, depth_confidence=settings["depth"])
    if "width" in settings:
        matcher = replace(matcher, width_confidence=settings["width"])
    loc = Localizer(lmap, LocalizeConfig(features=fcfg, matcher=matcher, match_first=settings["match_first"],
                                         nearest_refs=settings.get("nearest_refs", LocalizeConfig.nearest_refs),
                                         query_max_keypoints=settings.get("query_keypoints", 0)))
    rows, est = [], {}
    for q in queries:
        res, qf = loc.localize_image(q.name, images[q.name], q.camera, q.pose)
        rows.append({"extract": res.timings["extract"], "matching": res.timings["matching"], "total": res.seconds,
                     "pairs": len(res.matches), "keypoints": len(qf)})
        if res.pose is not None:
            est[q.name] = res.pose
    t, r = pose_errors(est, {q.name: q.pose for q in queries})
    rec = recall(t, r)
    med = {k: float(np.median([x[k] for x in rows])) for k in rows[0]}
    return {**settings, "query_max_keypoints": loc.config.query_max_keypoints, "median": med, "localized": len(est),
            "recall_1cm_1deg": rec["1cm_1deg"],
            "recall_5cm_5deg": rec["5cm_5deg"],
            "recall_10cm_10deg": rec["10cm_10deg"]}


def batch_and_cache(lmap, fcfg, query, image, threads: int) -> dict:
    """One query against its top-3 references: pairs one by one (pruning on) vs one batch (pruning off),
    and the reference side's share before the first layer."""
    import torch

    from limloc import learned

    torch.set_num_threads(threads)
    loc = Localizer(lmap, LocalizeConfig(features=fcfg))
    qf = extract_features(image, fcfg)
    refs = [n for n, _ in loc.retrieve(qf, query.pose)[:3]]
    feats = fcfg.name
    dflt = learned.GLUE_DEFAULTS[feats]
    pruned = learned.glue_model(feats, 0.1, dflt["depth_confidence"], dflt["width_confidence"], precision="bfloat16")
    flat = learned.glue_model(feats, 0.1, dflt["depth_confidence"], -1.0, precision="bfloat16")

    def side(fs):
        n = min(len(f) for f in fs)  # a batch needs equal counts: the strongest n of each
        return {"keypoints": torch.stack([torch.from_numpy(f.keypoints[:n]) for f in fs]),
                "descriptors": torch.stack([torch.from_numpy(f.descriptors[:n]) for f in fs]),
                "image_size": torch.tensor([[float(f.image_size[0]), float(f.image_size[1])] for f in fs])}

    def timed(fn, reps=2):
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        return best

    rf = [lmap.features[n] for n in refs]
    with torch.inference_mode():
        one_by_one = timed(lambda: [pruned({"image0": side([qf]), "image1": side([f])}) for f in rf])
        one_by_one_flat = timed(lambda: [flat({"image0": side([qf]), "image1": side([f])}) for f in rf])
        batched = timed(lambda: flat({"image0": side([qf] * len(rf)), "image1": side(rf)}))
        s = side([rf[0]])
        kp = learned_normalized(s)
        ref_side = timed(lambda: (pruned.input_proj(s["descriptors"]), pruned.posenc(kp)), reps=5)
        pair = timed(lambda: pruned({"image0": side([qf]), "image1": s}))
    return {"references": len(rf), "pairs_pruned_s": one_by_one, "pairs_flat_s": one_by_one_flat,
            "batch_flat_s": batched, "reference_side_s": ref_side, "pair_s": pair,
            "reference_side_share": ref_side / pair}


def learned_normalized(side: dict):
    from kornia.feature.lightglue import normalize_keypoints

    return normalize_keypoints(side["keypoints"], side["image_size"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--eval", required=True, help="a finished `limloc evaluate --methods limloc` output")
    p.add_argument("--data", required=True, help="the dataset it evaluated")
    p.add_argument("--features", default="aliked,disk,xfeat,sift")
    p.add_argument("--queries", type=int, default=10)
    p.add_argument("--json", default="benchmarks/results/learned_speed.json")
    p.add_argument("--variants", default="", help="run only the variants whose label contains one of these "
                   "comma-separated strings (default: all)")
    args = p.parse_args(argv)
    if args.variants and args.json == p.get_default("json"):
        p.error("--variants writes a partial run: give it its own --json")

    from limloc.learned import native_bfloat16

    native_bfloat16()  # initialises torch once (its threads), so that each variant's set_num_threads holds
    ds = load_dataset(args.data)
    queries = sorted(ds.queries, key=lambda q: q.name)[: args.queries]
    images = {q.name: q.load_image(grayscale=True) for q in queries}
    cpus = len(os.sched_getaffinity(0))
    report = {"dataset": str(ds.root), "queries": len(queries), "cpus": cpus, "platform": platform.platform(),
              "loadavg_start": list(os.getloadavg()), "features": {}}
    lines = ["# Learned features: query loop speed steps", "",
             f"{len(queries)} queries of {ds.root.name}, {cpus} CPUs; medians per query (extraction included).", "",
             "| features | variant | query keypoints | pairs | extract (s) | matching (s) | total (s) | localized | "
             "(1cm,1°) | (5cm,5°) | (10cm,10°) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for feats in [f.strip() for f in args.features.split(",") if f.strip()]:
        map_dir = Path(args.eval) / "maps" / f"limloc+{feats}"
        if not map_dir.is_dir():
            map_dir = Path(args.eval) / "maps" / "limloc"
        lmap = load_localization_map(map_dir, ds)
        fcfg = map_feature_config(map_dir)
        learned = any(feats in v for v in GLUE_FEATURES.values())
        runs = []
        wanted = [w.strip() for w in args.variants.split(",") if w.strip()]
        for label, settings in variants(learned, cpus):
            if wanted and not any(w in label for w in wanted):
                continue
            r = run_variant(lmap, fcfg, queries, images, settings)
            r["label"] = label
            runs.append(r)
            m = r["median"]
            lines.append(f"| {feats} | {label} | {m['keypoints']:.0f} | {m['pairs']:.0f} | {m['extract']:.3f} | "
                         f"{m['matching']:.3f} | "
                         f"{m['total']:.3f} | {r['localized']}/{len(queries)} | {r['recall_1cm_1deg']:.0f} | {r['recall_5cm_5deg']:.0f} | "
                         f"{r['recall_10cm_10deg']:.0f} |")
            print(lines[-1], flush=True)
        entry = {"map": str(map_dir), "runs": runs}
        if learned:
            entry["batch_and_cache"] = batch_and_cache(lmap, fcfg, queries[0], images[queries[0].name], cpus)
        report["features"][feats] = entry
    report["loadavg_end"] = list(os.getloadavg())
    bc = {f: e["batch_and_cache"] for f, e in report["features"].items() if "batch_and_cache" in e}
    if bc:
        lines += ["", "## One query against its top-3 references (bfloat16, all CPUs)", "",
                  "| features | 3 pairs, pruning (s) | 3 pairs, no pruning (s) | one batch of 3, no pruning (s) | "
                  "reference side before layer 1 (share of a pair) |", "|---|---|---|---|---|"]
        for f, b in bc.items():
            lines.append(f"| {f} | {b['pairs_pruned_s']:.3f} | {b['pairs_flat_s']:.3f} | {b['batch_flat_s']:.3f} | "
                         f"{100 * b['reference_side_share']:.2f} % |")
    lines += ["", f"Load average {report['loadavg_start'][0]:.1f} at the start, {report['loadavg_end'][0]:.1f} at the end."]
    write_report(args.json, str(Path(args.json).with_suffix(".md")), report, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
