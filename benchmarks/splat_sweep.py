"""Virtual image splatting: lift ratio, lift error and hidden-point leaks per splat setting.

    python benchmarks/splat_sweep.py --dataset DIR [--every K | --names A,B] [--scales 0.75,1,1.5]
        [--bands 0,2] [--occlusions surround,nearest] [--max-splat-px 12] [--edge-modes median,off] [--json OUT]

Per reference image, features and the default visibility are computed once; then for each
setting (exact pixels, then each occlusion x splat_scale x depth_band) the virtual image is rendered and every
keypoint lifted with the default LiftConfig (or each --edge-modes). Reported, pooled over images:

* lift ratio; lift error against the reference depth map at the keypoint's pixel (median, p90,
  fractions under 1 / 10 cm), as in stats.json;
* with a synthetic scene.json (exact geometry, :mod:`limloc.synthetic`): ``surf<1mm``, the
  fraction of lifted keypoints whose point lies within 1 mm of the plane of the surface hit by
  the keypoint's ray; ``hid_removed``, the fraction of truly hidden points projecting into the
  image (ray cast, :func:`limloc.synthetic.true_visible_mask`) that visibility removes;
  ``hid_absent``, the fraction of them absent from the virtual image (not used for lifting).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from limloc.stages import lift_errors  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from limloc.features import FeatureConfig, extract_features  # noqa: E402
from limloc.lift import LiftConfig, lift_keypoints  # noqa: E402
from limloc.virtual_image import VirtualImageConfig, estimate_spacing, render_virtual_image  # noqa: E402
from limloc.visibility import VisibilityConfig, compute_visibility  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--every", type=int, default=1, help="every K-th reference image")
    ap.add_argument("--names", default=None, help="comma-separated reference names")
    ap.add_argument("--scales", default="0.75,1.0,1.25,1.5")
    ap.add_argument("--max-splat-px", type=float, default=VirtualImageConfig().max_splat_px)
    ap.add_argument("--bands", default="2", help="depth_band values (units of the spacing)")
    ap.add_argument("--occlusions", default="surround", help="occlusion modes (VirtualImageConfig)")
    ap.add_argument("--edge-modes", default=LiftConfig().edge_mode)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    ds = load_dataset(args.dataset)
    views = [ds.reference(n) for n in args.names.split(",")] if args.names else list(ds.references[:: args.every])
    xyz = ds.cloud.xyz
    scene = None
    if (Path(args.dataset) / "scene.json").is_file():
        from limloc.synthetic import load_scene

        scene = load_scene(Path(args.dataset) / "scene.json")
    t = time.perf_counter()
    spacing = estimate_spacing(xyz)
    print(f"{len(views)} images, {len(xyz):,} points, spacing {100 * spacing:.3f} cm "
          f"({time.perf_counter() - t:.1f} s)", file=sys.stderr)
    settings = [("exact", None)] + [
        (f"{o[:4]} {float(s):g} b{float(b):g}", (float(s), float(b), o))
        for o in args.occlusions.split(",") for s in args.scales.split(",") for b in args.bands.split(",")
    ]
    lifts = [replace(LiftConfig(), edge_mode=m) for m in args.edge_modes.split(",")]
    acc: dict = {}
    for i, view in enumerate(views):
        t0 = time.perf_counter()
        feats = extract_features(view.load_image(grayscale=True), FeatureConfig())
        kp = feats.keypoints
        vis = compute_visibility(xyz, view.camera, view.pose, VisibilityConfig())
        depth = view.load_depth() if view.depth_path is not None else None
        hidden = None
        if scene is not None:
            from limloc.synthetic import ray_surface_distance, true_visible_mask

            fx = xyz[vis.frustum_idx]
            uv, ok = view.camera.project(view.pose.transform(fx))
            inside = ok & view.camera.in_image(np.nan_to_num(uv, nan=-1e9))
            truth = true_visible_mask(scene, fx, view.camera, view.pose)
            hidden = inside & ~truth
        for label, scale in settings:
            t1 = time.perf_counter()
            kw = {} if scale is None else dict(spacing=spacing, splat_scale=scale[0], depth_band=scale[1], occlusion=scale[2],
                                               max_splat_px=args.max_splat_px)
            vimg = render_virtual_image(xyz, vis.visible_idx, view.camera, view.pose, **kw)
            t_render = time.perf_counter() - t1
            in_vimg = np.zeros(len(xyz), bool)
            in_vimg[vimg.index[vimg.index >= 0]] = True
            for lc in lifts:
                key = f"{label} / {lc.edge_mode}"
                a = acc.setdefault(key, {"kp": 0, "lifted": 0, "err": [], "surf": [], "hid": 0, "removed": 0,
                                         "absent": 0, "render_s": 0.0})
                lift = lift_keypoints(kp, vimg, lc)
                hit = lift.point_idx >= 0
                a["kp"] += len(kp)
                a["lifted"] += int(hit.sum())
                a["render_s"] += t_render / len(lifts)
                if depth is not None:
                    a["err"].append(lift_errors(kp[hit], view.pose.transform(xyz[lift.point_idx[hit]]), view.camera, depth))
                if scene is not None:
                    a["surf"].append(ray_surface_distance(scene, view.camera, view.pose, kp[hit], xyz[lift.point_idx[hit]]))
                    a["hid"] += int(hidden.sum())
                    a["removed"] += int((hidden & ~vis.visible).sum())
                    a["absent"] += int((hidden & ~in_vimg[vis.frustum_idx]).sum())
        print(f"[{i + 1}/{len(views)}] {view.name} {time.perf_counter() - t0:.1f} s", file=sys.stderr)

    rows = {}
    for key, a in acc.items():
        r = {"lift_ratio": a["lifted"] / max(a["kp"], 1), "render_s_per_img": a["render_s"] / len(views)}
        if a["err"]:
            e = np.concatenate(a["err"])
            r.update(median_cm=100 * float(np.median(e)), p90_cm=100 * float(np.percentile(e, 90)),
                     below_1cm=float((e < 0.01).mean()), below_10cm=float((e < 0.10).mean()))
        if a["surf"]:
            s = np.concatenate(a["surf"])
            r.update(surf_1mm=float((s < 0.001).mean()), hid_removed=a["removed"] / max(a["hid"], 1),
                     hid_absent=a["absent"] / max(a["hid"], 1), hidden_points=a["hid"])
        rows[key] = r
    cols = ["lift_ratio", "median_cm", "p90_cm", "below_1cm", "below_10cm", "surf_1mm", "hid_removed",
            "hid_absent", "render_s_per_img"]
    print(f"{'setting':24s}" + "".join(f"{c:>12s}" for c in cols))
    for key, r in rows.items():
        print(f"{key:24s}" + "".join(f"{r[c]:12.4f}" if c in r else f"{'-':>12s}" for c in cols))
    if args.json:
        Path(args.json).write_text(json.dumps({"spacing": spacing, "images": [v.name for v in views],
                                               "max_splat_px": args.max_splat_px, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
