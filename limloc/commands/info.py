"""limloc info DATASET"""

from __future__ import annotations

import json

from ..dataset import load_dataset, summary


def register(sub) -> None:
    p = sub.add_parser("info", help="print a dataset's summary")
    p.add_argument("dataset", help="dataset directory in the native format")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def format_summary(s: dict) -> str:
    lines = [
        f"dataset          {s['dataset']}",
        f"reference images {s['reference_images']}",
        f"query images     {s['query_images']}",
        f"cloud points     {s['cloud_points']:,}" + (" (with colours)" if s["cloud_colors"] else ""),
        "cloud extent (m) " + " x ".join(f"{x:.2f}" for x in s["cloud_extent_m"]),
        f"camera models    {', '.join(s['camera_models'])}",
        f"query GT poses   {'yes' if s['query_ground_truth'] else 'no'}",
        f"reference depth  {'yes' if s['reference_depth'] else 'no'}",
        f"query depth      {'yes' if s['query_depth'] else 'no'}",
    ]
    tiles = s.get("cloud_tiles")
    if tiles:
        sp = f", spacing {100 * tiles['spacing_m']:.1f} cm" if tiles["spacing_m"] is not None else ""
        lines.append(f"cloud tiles      {tiles['tiles']} of {tiles['tile_size_m']:g} m, points per tile median "
                     f"{tiles['points_per_tile_median']:,}, max {tiles['points_per_tile_max']:,}{sp}")
    cap = s.get("capture")
    if cap:
        lines.append(f"imported from    {cap['importer']}")
        if cap["sweeps"] is not None:
            lines.append(f"sweeps           {cap['sweeps']} (deskew {'on' if cap['deskew'] else 'off'})")
        if cap["scans"] is not None:
            lines.append(f"scans            {cap['scans']}")
        if cap["depth_maps"]:
            lines.append(f"depth maps       {cap['depth_maps']}")
        if cap["trajectory_span_s"] is not None:
            lines.append(f"trajectory       {cap['trajectory_span_s']:.2f} s, speed {cap['speed_median_m_s']:.2f} m/s "
                         f"median, {cap['speed_max_m_s']:.2f} max")
    return "\n".join(lines)


def run(args) -> int:
    s = summary(load_dataset(args.dataset))
    print(json.dumps(s, indent=1) if args.json else format_summary(s))
    return 0
