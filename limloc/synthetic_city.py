"""A generated city block for scale tests (extends :mod:`limloc.synthetic`): exact geometry at any size.

Streets on a grid between building blocks (textured facades of varied heights), parked cars and
trees along the kerbs that occlude the facades, and a mapping trajectory along every street with a
camera pair (looking ahead-left and ahead-right) every few metres. The LiDAR cloud is sampled
surface patch by surface patch and streamed into a tile store (:func:`limloc.tiles.write_chunks`),
so 10M or 300M points are generated without holding them in memory; images and depth maps are
rendered with :func:`limloc.synthetic.render`.

    python -m limloc.synthetic_city OUT [--points 10000000 | --spacing 0.03] [--blocks 3 3]
        [--camera-blocks 2 2] [--step 4] [--max-references N] [--no-colors]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from .camera import Camera, Pose
from .errors import LimlocError
from .synthetic import Box, Scene, save_scene, surface_colors, write_views, yaw_pitch_pose

CITY_CAMERA = Camera("PINHOLE", 640, 480, (420.0, 420.0, 320.0, 240.0))
BLOCK_M = 40.0
STREET_M = 14.0
EYE_M = 2.2
# Points per generated chunk, and the side of the surface patches sampled one at a time.
CHUNK_POINTS = 2_000_000
PATCH_M = 10.0


def make_city_scene(blocks: tuple[int, int] = (3, 3), block_m: float = BLOCK_M, street_m: float = STREET_M,
                    seed: int = 5, texel: float = 0.05) -> Scene:
    """Building blocks on a grid of streets, two buildings per block of different heights, cars
    parked along the kerbs and trees on the pavements (trunk and crown)."""
    nx, ny = (int(b) for b in blocks)
    if nx < 1 or ny < 1 or block_m < 10 or street_m < 8:
        raise LimlocError(f"make_city_scene: needs >= 1 x 1 blocks of >= 10 m and streets >= 8 m, got "
                          f"{blocks}, {block_m}, {street_m}")
    rng = np.random.default_rng(seed)
    B, S = float(block_m), float(street_m)
    X, Y = nx * B + (nx + 1) * S, ny * B + (ny + 1) * S
    under = ("-z",)
    boxes = [Box("ground", (X / 2, Y / 2, -0.05), (X, Y, 0.1), skip_faces=("-z", "+x", "-x", "+y", "-y"))]
    for i in range(nx):
        for j in range(ny):
            x0, y0 = S + i * (B + S), S + j * (B + S)
            split = B * rng.uniform(0.35, 0.65)
            for k, (xa, xb) in enumerate(((0.0, split), (split, B))):
                h = rng.uniform(8.0, 25.0)
                boxes.append(Box(f"building_{i}_{j}_{k}", (x0 + (xa + xb) / 2, y0 + B / 2, h / 2),
                                 (xb - xa - 0.02, B, h), skip_faces=under))
    # Kerbside objects along each block's four sides (facade, outward normal into the street, run
    # direction): cars parked 2.6 m out, trees 1.4 m out with their crowns above the cars' roofs.
    for i in range(nx):
        for j in range(ny):
            x0, y0 = S + i * (B + S), S + j * (B + S)
            sides = [((x0, y0), (0, -1), (1, 0)), ((x0, y0 + B), (0, 1), (1, 0)),
                     ((x0, y0), (-1, 0), (0, 1)), ((x0 + B, y0), (1, 0), (0, 1))]
            for si, (start, n, d) in enumerate(sides):
                n, d = np.asarray(n, np.float64), np.asarray(d, np.float64)
                yaw = 0.0 if d[0] else 90.0
                for s in np.arange(5.0, B - 4.0, 10.0):
                    p = np.asarray(start) + (s + rng.uniform(-1.0, 1.0)) * d
                    kind, name = rng.random(), f"{i}_{j}_{si}_{int(s)}"
                    if kind < 0.45:
                        c = p + 2.6 * n
                        boxes.append(Box(f"car_{name}", (c[0], c[1], 0.75), (4.2, 1.8, 1.5),
                                         yaw_deg=yaw + rng.uniform(-4, 4), skip_faces=under))
                    elif kind < 0.8:
                        c = p + 1.4 * n
                        boxes.append(Box(f"trunk_{name}", (c[0], c[1], 1.5), (0.35, 0.35, 3.0),
                                         skip_faces=("-z", "+z")))
                        boxes.append(Box(f"crown_{name}", (c[0], c[1], 4.0), (2.2, 2.2, 2.0),
                                         yaw_deg=rng.uniform(0, 90)))
    return Scene(tuple(boxes), seed, light=(X / 2, Y / 2, 60.0), texel=texel)


def city_poses(step_m: float = 4.0, blocks: tuple[int, int] = (3, 3), block_m: float = BLOCK_M,
               street_m: float = STREET_M, query_every: int = 10) -> tuple[list[Pose], list[Pose]]:
    """Reference poses along the centre line of every street around the first ``blocks`` blocks,
    a camera pair every ``step_m`` (ahead-left and ahead-right, 45 degrees off the driving
    direction, 5 degrees up), and query poses between every ``query_every``-th pair, 1 m off the
    centre line, looking 20 degrees off ahead."""
    nx, ny = blocks
    B, S = float(block_m), float(street_m)
    X, Y = nx * B + (nx + 1) * S, ny * B + (ny + 1) * S
    lines = [((S / 2, S / 2 + j * (B + S)), (X - S / 2, S / 2 + j * (B + S))) for j in range(ny + 1)]
    lines += [((S / 2 + i * (B + S), S / 2), (S / 2 + i * (B + S), Y - S / 2)) for i in range(nx + 1)]
    refs, queries = [], []
    n = 0
    for a, b in lines:
        a, b = np.asarray(a), np.asarray(b)
        length = float(np.linalg.norm(b - a))
        d = (b - a) / length
        heading = float(np.degrees(np.arctan2(d[1], d[0])))
        for s in np.arange(step_m / 2, length, step_m):
            eye = np.r_[a + s * d, EYE_M]
            refs += [yaw_pitch_pose(eye, heading + 45.0, 5.0), yaw_pitch_pose(eye, heading - 45.0, 5.0)]
            if n % query_every == query_every // 2:
                q = eye + np.r_[1.0 * d[1], -1.0 * d[0], 0.0] + np.r_[d * step_m / 2, 0.0]
                queries.append(yaw_pitch_pose(q, heading + (20.0 if n % 2 else -20.0), 3.0))
            n += 1
    return refs, queries


def _box_bounds(boxes) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (B, 3) world bounds of (yawed) boxes, conservatively by their xy diagonal."""
    c = np.array([b.center for b in boxes])
    size = np.array([b.size for b in boxes])
    r = 0.5 * np.hypot(size[:, 0], size[:, 1])
    half = np.stack([r, r, size[:, 2] / 2], axis=1)
    return c - half, c + half


def city_cloud_chunks(scene: Scene, spacing: float, seed: int = 0, chunk: int = CHUNK_POINTS, colors: bool = True,
                      patch_m: float = PATCH_M):
    """(xyz (n, 3) float64, rgb (n, 3) uint8 or None without ``colors``) chunks of about ``chunk``
    points of the scene's LiDAR samples: one jittered sample per ``spacing`` cell of every
    sampled surface (as :func:`limloc.synthetic.sample_cloud`), without points inside another
    box; generated in patches of ``patch_m`` metres, each tested against the boxes near it only."""
    if not spacing > 0:
        raise LimlocError(f"city cloud: spacing must be > 0, got {spacing}")
    blo, bhi = _box_bounds(scene.boxes)
    solid = np.array([not b.inward for b in scene.boxes])
    buf: list[np.ndarray] = []
    rgbs: list[np.ndarray] = []
    held = 0
    for k, s in enumerate(scene.surfaces):
        if not s.sampled:
            continue
        lu, lv = s.extent
        nu, nv = max(1, int(round(lu / spacing))), max(1, int(round(lv / spacing)))
        step = max(1, int(round(patch_m / spacing)))
        for iu in range(0, nu, step):
            for iv in range(0, nv, step):
                rng = np.random.default_rng([seed, k, iu, iv])
                a, b = np.meshgrid(np.arange(iu, min(nu, iu + step)), np.arange(iv, min(nv, iv + step)))
                a = (a.ravel() + rng.uniform(0, 1, a.size)) / nu
                b = (b.ravel() + rng.uniform(0, 1, b.size)) / nv
                p = s.origin + a[:, None] * s.u + b[:, None] * s.v
                lo, hi = p.min(axis=0) - 1e-3, p.max(axis=0) + 1e-3
                near = np.flatnonzero(solid & (bhi >= lo).all(axis=1) & (blo <= hi).all(axis=1))
                keep = np.ones(len(p), bool)
                for j in near.tolist():
                    if j != s.box:
                        keep &= ~scene.boxes[j].contains(p)
                p = p[keep]
                if not len(p):
                    continue
                buf.append(p)
                if colors:
                    rgbs.append(np.clip(surface_colors(scene, p, np.full(len(p), k)) + 0.5, 0, 255).astype(np.uint8))
                held += len(p)
                if held >= chunk:
                    yield np.concatenate(buf), (np.concatenate(rgbs) if colors else None)
                    buf, rgbs, held = [], [], 0
    if held:
        yield np.concatenate(buf), (np.concatenate(rgbs) if colors else None)


def city_spacing(scene: Scene, points: int) -> float:
    """The sample spacing giving about ``points`` points over the scene's sampled surfaces."""
    area = sum(s.area for s in scene.surfaces if s.sampled)
    return float(np.sqrt(area / int(points)))


def write_city_dataset(out: str | os.PathLike, points: int | None = 10_000_000, blocks: tuple[int, int] = (3, 3),
                       step_m: float = 4.0, seed: int = 5, tile_size: float = 20.0, camera: Camera = CITY_CAMERA,
                       max_references: int | None = None, camera_blocks: tuple[int, int] | None = None,
                       spacing: float | None = None, colors: bool = True, overwrite: bool = False,
                       progress: bool = False) -> Path:
    """A native dataset of the generated city: rendered references and queries with exact depth,
    ``scene.json``, and its cloud as a tile store ``pointcloud.tiles`` of about ``points`` points
    (or at ``spacing`` metres).

    camera_blocks: the trajectory drives around these first blocks only (all by default), so a
        larger city grows the cloud and not what the cameras see.
    max_references: keep this many references, evenly along the trajectory (all by default).
    colors: colour the cloud from the textures (False: a cloud without colours, and only the
        textures the views see are made).
    """
    from .dataset import DatasetWriter
    from .tiles import write_chunks

    scene = make_city_scene(blocks, seed=seed)
    refs, queries = city_poses(step_m, blocks if camera_blocks is None else camera_blocks)
    if max_references is not None and max_references < len(refs):
        refs = [refs[i] for i in np.linspace(0, len(refs) - 1, int(max_references)).round().astype(int)]
    with DatasetWriter(out, overwrite=overwrite) as w:
        write_views(w, scene, camera, refs, queries, digits=4)
        if progress:
            print(f"rendered {len(refs)} references and {len(queries)} queries", file=sys.stderr)
        if spacing is None:
            spacing = city_spacing(scene, points)
        index = write_chunks([("city", city_cloud_chunks(scene, spacing, seed, colors=colors))],
                             w.tmp / "pointcloud.tiles", tile_size)
        if progress:
            print(f"cloud: {index['points']:,} points in {len(index['tiles'])} tiles, "
                  f"{index['points_per_s'] / 1e6:.1f}M points/s", file=sys.stderr)
        save_scene(w.tmp / "scene.json", scene)
        return w.commit()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Write the generated city dataset (tile store cloud).")
    p.add_argument("out")
    p.add_argument("--points", type=int, default=10_000_000)
    p.add_argument("--blocks", type=int, nargs=2, default=(3, 3))
    p.add_argument("--step", type=float, default=4.0)
    p.add_argument("--spacing", type=float, default=None, help="cloud spacing in metres (instead of --points)")
    p.add_argument("--camera-blocks", type=int, nargs=2, default=None)
    p.add_argument("--max-references", type=int, default=None)
    p.add_argument("--no-colors", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    write_city_dataset(a.out, a.points, tuple(a.blocks), a.step, max_references=a.max_references,
                       camera_blocks=None if a.camera_blocks is None else tuple(a.camera_blocks),
                       spacing=a.spacing, colors=not a.no_colors, overwrite=a.overwrite, progress=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
