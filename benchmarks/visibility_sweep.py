"""Visibility precision/recall against reference depth maps, per mode and parameter; lift error.

    python benchmarks/visibility_sweep.py --dataset DIR [--images N] [--json OUT] [--lift] [--quick]

A frustum point is truly visible when its camera z agrees with the reference depth map at its
pixel within max(3 cm, 2 %) ("strict") or max(6 cm, 4 %) ("loose"); points on pixels without
depth are left out. Counts are pooled over the sampled images. precision = |vis & true| / |vis|,
recall = |vis & true| / |true|.

With --lift, SIFT keypoints of the same images are lifted through the default visibility's virtual
image and compared with the depth map's back-projection at the keypoint (median error, fraction
under 10 cm, lift ratio) for each lift edge mode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from limloc.dataset import load_dataset  # noqa: E402
from limloc.lift import EDGE_MODES, LIFT_AMBIGUOUS, LiftConfig, lift_keypoints  # noqa: E402
from limloc.virtual_image import render_virtual_image  # noqa: E402
from limloc.visibility import (  # noqa: E402
    VisibilityConfig,
    frustum_cull,
    visibility_ground_truth,
    visible_in_frustum,
)

TOLERANCES = {"strict": (0.03, 0.02), "loose": (0.06, 0.04)}


def sweep_configs(quick: bool) -> list[VisibilityConfig]:
    base = VisibilityConfig()
    cfgs = [replace(base, mode="none")]
    ks = (3.0, 4.0, 5.0) if quick else (3.5, 4.0, 4.25, 4.5, 5.0)
    cfgs += [replace(base, mode="shell-hpr", s_min=1.0, s_max=2.0, hpr_exponent=k) for k in ks]
    if not quick:
        # Only the radius matters (R0 equivalence); other shells move the useful k.
        cfgs += [replace(base, mode="shell-hpr", s_min=a, s_max=b, hpr_exponent=4.0) for a, b in ((0.1, 1.0), (1.0, 10.0))]
        cfgs += [replace(base, mode="hpr", hpr_exponent=k) for k in (3.0, 4.0, 5.0)]
    blocks = (2,) if quick else (1, 2, 3, 4)
    tols = ((0.03, 0.02),) if quick else ((0.02, 0.01), (0.03, 0.02), (0.05, 0.03))
    cfgs += [
        replace(base, mode="zbuffer", zbuffer_block_px=b, zbuffer_abs_tol=a, zbuffer_rel_tol=r)
        for b in blocks
        for a, r in tols
    ]
    return cfgs


def label(cfg: VisibilityConfig) -> str:
    if cfg.mode == "shell-hpr":
        return f"shell-hpr s=[{cfg.s_min:g},{cfg.s_max:g}] k={cfg.hpr_exponent:g}"
    if cfg.mode == "hpr":
        return f"hpr k={cfg.hpr_exponent:g}"
    if cfg.mode == "zbuffer":
        return f"zbuffer {cfg.zbuffer_block_px}px tol=max({cfg.zbuffer_abs_tol:g},{cfg.zbuffer_rel_tol:g}z)"
    return cfg.mode


def sample_views(ds, n: int):
    refs = [v for v in ds.references if v.depth_path is not None]
    if not refs:
        raise SystemExit(f"{ds.root}: no reference depth maps to compare against")
    pick = np.unique(np.linspace(0, len(refs) - 1, min(n, len(refs))).round().astype(int))
    return [refs[i] for i in pick]


def visibility_sweep(xyz, views, cfgs) -> list[dict]:
    counts = {label(c): {t: np.zeros(3, np.int64) for t in TOLERANCES} for c in cfgs}
    times = {label(c): [] for c in cfgs}
    npts = []
    margin = cfgs[0].frustum_margin_px
    for i, view in enumerate(views):
        depth = view.load_depth()
        idx, pts = frustum_cull(xyz, view.camera, view.pose, margin)
        uv, _ = view.camera.project(pts)
        npts.append(len(idx))
        truth = {t: visibility_ground_truth(pts, uv, depth, *tol) for t, tol in TOLERANCES.items()}
        for cfg in cfgs:
            t0 = time.perf_counter()
            vis, _, _ = visible_in_frustum(pts, view.camera, cfg)
            times[label(cfg)].append(time.perf_counter() - t0)
            for t, (tr, valid) in truth.items():
                v = vis & valid
                counts[label(cfg)][t] += [(v & tr).sum(), v.sum(), tr.sum()]
        print(f"  image {i + 1}/{len(views)} {view.name}: {len(idx)} frustum points", file=sys.stderr)
    rows = []
    for cfg in cfgs:
        row = {"label": label(cfg), "config": asdict(cfg), "seconds_per_image": float(np.mean(times[label(cfg)]))}
        for t, (tp, nv, nt) in counts[label(cfg)].items():
            row[t] = {"precision": float(tp / max(nv, 1)), "recall": float(tp / max(nt, 1))}
        rows.append(row)
    print(f"frustum points per image: mean {np.mean(npts):.0f}, max {np.max(npts)}", file=sys.stderr)
    return rows


def lift_eval(xyz, views, vis_cfg: VisibilityConfig, max_keypoints: int = 4096) -> list[dict]:
    import cv2

    from limloc.visibility import compute_visibility

    sift = cv2.SIFT_create(nfeatures=max_keypoints)
    base = LiftConfig()
    cfgs = [base] + [replace(base, edge_mode=m) for m in EDGE_MODES if m != base.edge_mode]
    cfgs += [replace(base, max_px=1.5), replace(base, max_px=1.5, edge_mode="off")]
    acc = {i: {"err": [], "n": 0, "lifted": 0, "ambiguous": 0} for i in range(len(cfgs))}
    for view in views:
        img = view.load_image(grayscale=True)
        kps = sift.detect(img, None)
        # OpenCV keypoint coordinates already put pixel centres at integers.
        kp = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        depth = view.load_depth()
        vis = compute_visibility(xyz, view.camera, view.pose, vis_cfg)
        vimg = render_virtual_image(xyz, vis.visible_idx, view.camera, view.pose)
        pix = np.floor(kp + 0.5).astype(int)
        d = depth[pix[:, 1].clip(0, depth.shape[0] - 1), pix[:, 0].clip(0, depth.shape[1] - 1)]
        ref = view.camera.unproject(kp) * d[:, None]
        for i, lc in enumerate(cfgs):
            lift = lift_keypoints(kp, vimg, lc)
            ok = lift.lifted
            both = ok & (d > 0)
            p = view.pose.transform(xyz[lift.point_idx[both]])
            acc[i]["err"].append(np.linalg.norm(p - ref[both], axis=1))
            acc[i]["n"] += len(kp)
            acc[i]["lifted"] += int(ok.sum())
            acc[i]["ambiguous"] += int((lift.reason == LIFT_AMBIGUOUS).sum())
    rows = []
    for i, lc in enumerate(cfgs):
        e = np.concatenate(acc[i]["err"]) if acc[i]["err"] else np.zeros(0)
        rows.append(
            {
                "config": asdict(lc),
                "label": f"{lc.edge_mode} max_px={lc.max_px:g}",
                "keypoints": acc[i]["n"],
                "lift_ratio": acc[i]["lifted"] / max(acc[i]["n"], 1),
                "ambiguous": acc[i]["ambiguous"] / max(acc[i]["n"], 1),
                "median_err_m": float(np.median(e)) if len(e) else None,
                "mean_err_m": float(np.mean(e)) if len(e) else None,
                "under_10cm": float((e < 0.10).mean()) if len(e) else None,
                "under_2cm": float((e < 0.02).mean()) if len(e) else None,
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, type=Path)
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--lift", action="store_true", help="also measure lift error with SIFT keypoints")
    ap.add_argument("--lift-exponents", type=float, nargs="*", help="shell-hpr k values for --lift (default: the default k)")
    ap.add_argument("--no-sweep", action="store_true", help="skip the visibility sweep")
    ap.add_argument("--quick", action="store_true", help="a handful of configurations")
    args = ap.parse_args(argv)

    ds = load_dataset(args.dataset, check_images=False)
    xyz = ds.cloud.xyz
    views = sample_views(ds, args.images)
    print(f"{ds.root}: {len(xyz)} points, {len(views)} images", file=sys.stderr)
    out = {"dataset": str(ds.root), "images": [v.name for v in views], "cloud_points": len(xyz)}
    if not args.no_sweep:
        rows = visibility_sweep(xyz, views, sweep_configs(args.quick))
        out["visibility"] = rows
        print(f"\n{'mode':44s} {'strict P/R':>13s} {'loose P/R':>13s} {'s/img':>6s}")
        for r in rows:
            s, lo = r["strict"], r["loose"]
            print(
                f"{r['label']:44s} {s['precision']:6.3f}/{s['recall']:.3f} "
                f"{lo['precision']:6.3f}/{lo['recall']:.3f} {r['seconds_per_image']:6.2f}"
            )
    if args.lift:
        rows = []
        for k in args.lift_exponents or [VisibilityConfig().hpr_exponent]:
            vcfg = replace(VisibilityConfig(), hpr_exponent=k)
            for r in lift_eval(xyz, views, vcfg):
                r["label"] = f"k={k:g} {r['label']}"
                r["visibility"] = asdict(vcfg)
                rows.append(r)
        out["lift"] = rows
        print(f"\n{'lift':32s} {'ratio':>6s} {'ambig':>6s} {'median':>7s} {'<10cm':>6s} {'<2cm':>6s}")
        for r in rows:
            print(
                f"{r['label']:32s} {r['lift_ratio']:6.3f} {r['ambiguous']:6.3f} "
                f"{r['median_err_m'] * 100:6.2f}c {r['under_10cm']:6.3f} {r['under_2cm']:6.3f}"
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
