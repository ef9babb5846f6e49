"""Generated scenes with exact ground truth: box scenes, ray-cast renderings, LiDAR-like clouds.

A :class:`Scene` is a list of (possibly yawed) boxes. Every box face is a planar rectangle
(a :class:`Surface`, two triangles) with its own procedural texture, mapped by the face's
in-plane coordinates in metres, so a surface point has the same colour from every view (and in
the cloud). Rendering casts rays through pixel centres with Open3D's ``RaycastingScene`` and
refines each hit on its triangle's plane in float64, so depth maps are exact.

The embedded demo scene (``assets/demo_scene``) is regenerated with::

    python -m limloc.synthetic --demo OUT
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .camera import Camera, Pose
from .errors import LimlocError

SCENE_FORMAT = "limloc-synthetic-scene"
SCENE_VERSION = 1
FACES = ("+x", "-x", "+y", "-y", "+z", "-z")
# Points on a face that lie within this distance inside another solid box are dropped.
INSIDE_EPS = 1e-4

DEMO_SEED = 7
DEMO_CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
DEMO_CLOUD_SPACING = 0.019
DEMO_N_REF = 26
DEMO_N_QUERY = 10


# ---------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Box:
    """An oriented box: ``size`` along its local axes, rotated by ``yaw_deg`` about world z.

    ``inward`` makes the faces point inside (a room shell; not a solid). ``skip_faces`` lists
    faces (``+x`` ... ``-z``, local axes) left out of the LiDAR cloud because they rest against
    something; they stay in the mesh.
    """

    name: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw_deg: float = 0.0
    inward: bool = False
    skip_faces: tuple[str, ...] = ()

    def __post_init__(self):
        c = tuple(float(x) for x in self.center)
        s = tuple(float(x) for x in self.size)
        if len(c) != 3 or len(s) != 3 or not np.isfinite(c + s).all():
            raise LimlocError(f"box {self.name!r}: center and size must be 3 finite numbers")
        if min(s) <= 0:
            raise LimlocError(f"box {self.name!r}: size must be positive, got {list(s)}")
        bad = [f for f in self.skip_faces if f not in FACES]
        if bad:
            raise LimlocError(f"box {self.name!r}: unknown faces {bad} (expected {', '.join(FACES)})")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "size", s)
        object.__setattr__(self, "yaw_deg", float(self.yaw_deg))
        object.__setattr__(self, "skip_faces", tuple(self.skip_faces))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) world_from_box rotation (columns = local axes in world)."""
        a = np.deg2rad(self.yaw_deg)
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def contains(self, xyz: np.ndarray, eps: float = INSIDE_EPS) -> np.ndarray:
        """(N,) bool: points inside the box grown by eps on every side."""
        local = (np.asarray(xyz, dtype=np.float64) - self.center) @ self.rotation
        return (np.abs(local) <= np.asarray(self.size) / 2 + eps).all(axis=1)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "center": list(self.center),
            "size": list(self.size),
            "yaw_deg": self.yaw_deg,
            "inward": self.inward,
            "skip_faces": list(self.skip_faces),
        }


@dataclass(frozen=True, eq=False)
class Surface:
    """A planar rectangle ``origin + a*u + b*v``, a, b in [0, 1]; visible side ``normal``."""

    name: str
    box: int
    origin: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)
    v: np.ndarray = field(repr=False)
    sampled: bool = True

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def extent(self) -> tuple[float, float]:
        """(|u|, |v|) in metres."""
        return float(np.linalg.norm(self.u)), float(np.linalg.norm(self.v))

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.u, self.v)))

    def local(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) points on the surface -> (N, 2) in-plane coordinates in metres."""
        lu, lv = self.extent
        d = np.asarray(xyz, dtype=np.float64) - self.origin
        return np.stack([d @ (self.u / lu), d @ (self.v / lv)], axis=1)


def box_surfaces(box: Box, index: int) -> list[Surface]:
    """The six faces of a box, normals outward (inward for a room shell)."""
    R = box.rotation
    h = np.asarray(box.size) / 2
    out = []
    for face in FACES:
        a = "xyz".index(face[1])
        sign = 1.0 if face[0] == "+" else -1.0
        b, c = (a + 1) % 3, (a + 2) % 3  # e_b x e_c = e_a
        corner = np.zeros(3)
        corner[a] = sign * h[a]
        corner[b], corner[c] = -h[b], -h[c]
        eu, ev = np.zeros(3), np.zeros(3)
        eu[b], ev[c] = 2 * h[b], 2 * h[c]
        if (sign < 0) != box.inward:
            eu, ev = ev, eu  # flip the normal
        origin = np.asarray(box.center) + R @ corner
        out.append(Surface(f"{box.name}{face}", index, origin, R @ eu, R @ ev, face not in box.skip_faces))
    return out


@dataclass(frozen=True)
class Scene:
    """Boxes with per-surface procedural textures.

    seed: texture seed. light: (3,) point light for the (view-independent) shading.
    texel: texture resolution in metres.
    """

    boxes: tuple[Box, ...]
    seed: int = 0
    light: tuple[float, float, float] = (3.0, 2.0, 2.8)
    texel: float = 0.005

    def __post_init__(self):
        object.__setattr__(self, "boxes", tuple(self.boxes))
        object.__setattr__(self, "light", tuple(float(x) for x in self.light))
        if not self.boxes:
            raise LimlocError("scene: needs at least one box")
        if not self.texel > 0:
            raise LimlocError(f"scene: texel must be positive, got {self.texel}")

    @cached_property
    def surfaces(self) -> tuple[Surface, ...]:
        return tuple(s for i, b in enumerate(self.boxes) for s in box_surfaces(b, i))

    @cached_property
    def vertices(self) -> np.ndarray:
        """(4S, 3) float64 rectangle corners, four per surface."""
        return np.concatenate(
            [np.stack([s.origin, s.origin + s.u, s.origin + s.u + s.v, s.origin + s.v]) for s in self.surfaces]
        )

    @cached_property
    def triangles(self) -> np.ndarray:
        """(2S, 3) int64 vertex indices, counter-clockwise seen from the visible side."""
        base = 4 * np.arange(len(self.surfaces))[:, None, None]
        return (base + np.array([[0, 1, 2], [0, 2, 3]])).reshape(-1, 3)

    @cached_property
    def triangle_surface(self) -> np.ndarray:
        """(2S,) int64 surface index of each triangle."""
        return np.repeat(np.arange(len(self.surfaces)), 2)

    @cached_property
    def _planes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-triangle unit normal (2S, 3) and offset n.x (2S,), float64."""
        n = np.repeat(np.stack([s.normal for s in self.surfaces]), 2, axis=0)
        o = np.repeat(np.stack([s.origin for s in self.surfaces]), 2, axis=0)
        return n, (n * o).sum(axis=1)

    @cached_property
    def raycaster(self):
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)),
            o3d.core.Tensor(self.triangles.astype(np.uint32)),
        )
        return rc

    @cached_property
    def textures(self) -> "_Textures":
        """Per-surface (Nv, Nu, 3) uint8 textures (row = v, column = u), each made on first use
        (a large scene's cloud or views need only some)."""
        return _Textures(self)

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.triangles, process=False)

    def to_json(self) -> dict:
        return {
            "format": SCENE_FORMAT,
            "version": SCENE_VERSION,
            "seed": int(self.seed),
            "light": list(self.light),
            "texel": float(self.texel),
            "boxes": [b.to_json() for b in self.boxes],
        }

    @staticmethod
    def from_json(data: dict, where: str = "scene") -> "Scene":
        if not isinstance(data, dict) or data.get("format") != SCENE_FORMAT:
            raise LimlocError(f"{where}: not a {SCENE_FORMAT} file")
        if data.get("version") != SCENE_VERSION:
            raise LimlocError(f"{where}: unsupported version {data.get('version')!r}")
        try:
            boxes = tuple(
                Box(b["name"], tuple(b["center"]), tuple(b["size"]), b.get("yaw_deg", 0.0),
                    bool(b.get("inward", False)), tuple(b.get("skip_faces", ())))
                for b in data["boxes"]
            )
            return Scene(boxes, int(data["seed"]), tuple(data["light"]), float(data["texel"]))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            if isinstance(e, LimlocError):
                raise LimlocError(f"{where}: {e}") from e
            raise LimlocError(f"{where}: malformed scene ({e.__class__.__name__}: {e})") from e


class _Textures:
    """scene.textures[k]: surface k's texture, deterministic in (scene seed, k)."""

    def __init__(self, scene: Scene):
        self._scene, self._made = scene, {}

    def __len__(self) -> int:
        return len(self._scene.surfaces)

    def __getitem__(self, k: int) -> np.ndarray:
        if k not in self._made:
            sc = self._scene
            self._made[k] = make_texture(np.random.default_rng([sc.seed, k]), sc.surfaces[k].extent, sc.texel)
        return self._made[k]


def save_scene(path: str | os.PathLike, scene: Scene) -> None:
    Path(path).write_text(json.dumps(scene.to_json(), indent=1))


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene.json (e.g. ``assets/demo_scene/scene.json``)."""
    from .dataset import read_json

    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: scene file not found")
    return Scene.from_json(read_json(path, "a scene object"), str(path))


# ---------------------------------------------------------------------------- textures


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[float, float],
                 channels: int) -> np.ndarray:
    """(H, W, C) float32 smooth noise in [-1, 1] with ``cells`` (rows, cols) lattice cells.

    Separable smoothstep interpolation in plain numpy (no BLAS, no transcendental functions),
    so the result is bit-identical across machines.
    """
    H, W = shape
    gh, gw = int(np.ceil(cells[0])) + 2, int(np.ceil(cells[1])) + 2
    G = rng.uniform(-1.0, 1.0, (gh, gw, channels)).astype(np.float32)

    def axis(n: int, c: float):
        x = (np.arange(n) + 0.5) * (c / n)
        i = np.floor(x).astype(np.int64)
        f = (x - i).astype(np.float32)
        return i, (f * f * (3 - 2 * f))[:, None]

    iu, wu = axis(W, cells[1])
    A = G[:, iu] * (1 - wu) + G[:, iu + 1] * wu  # (gh, W, C)
    iv, wv = axis(H, cells[0])
    return A[iv] * (1 - wv[:, :, None]) + A[iv + 1] * wv[:, :, None]


def make_texture(rng: np.random.Generator, extent: tuple[float, float], texel: float) -> np.ndarray:
    """A distinctive, non-repeating texture for a surface of extent (|u|, |v|) metres.

    Multi-scale colour noise, random filled shapes and letters, fine grain on top.
    Returns (Nv, Nu, 3) uint8.
    """
    import cv2

    lu, lv = extent
    nu, nv = max(2, int(np.ceil(lu / texel))), max(2, int(np.ceil(lv / texel)))
    base = rng.uniform(70, 190, 3).astype(np.float32)
    img = np.broadcast_to(base, (nv, nu, 3)).copy()
    for scale, amp in ((0.8, 45.0), (0.25, 30.0)):
        img += amp * _value_noise(rng, (nv, nu), (lv / scale, lu / scale), 3)
    img = np.clip(img, 0, 255).astype(np.uint8)

    area = lu * lv
    n_shapes = int(rng.poisson(70 * area))
    # All shape parameters drawn at once so the stream is independent of cv2.
    kind = rng.integers(0, 4, n_shapes)
    centre = rng.uniform(0, 1, (n_shapes, 2)) * [nu, nv]
    radius = rng.uniform(0.012, 0.07, n_shapes) / texel
    colour = rng.integers(0, 256, (n_shapes, 3))
    angle = rng.uniform(0, 360, n_shapes)
    aspect = rng.uniform(0.3, 1.0, n_shapes)
    verts = rng.uniform(-1, 1, (n_shapes, 4, 2))
    for k in range(n_shapes):  # a few hundred shapes per surface, drawn by cv2
        c = tuple(int(x) for x in colour[k])
        cx, cy = int(centre[k, 0]), int(centre[k, 1])
        r = max(2, int(radius[k]))
        if kind[k] == 0:
            cv2.circle(img, (cx, cy), r, c, -1, cv2.LINE_AA)
        elif kind[k] == 1:
            cv2.ellipse(img, (cx, cy), (r, max(1, int(r * aspect[k]))), float(angle[k]), 0, 360, c, -1,
                        cv2.LINE_AA)
        else:
            n = 3 if kind[k] == 2 else 4
            pts = (np.array([cx, cy]) + verts[k, :n] * r).astype(np.int32)
            cv2.fillPoly(img, [pts], c, cv2.LINE_AA)

    n_text = int(rng.poisson(35 * area))
    chars = np.array(list("ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#&%@"))
    pos = rng.uniform(0, 1, (n_text, 2)) * [nu, nv]
    height = rng.uniform(0.025, 0.09, n_text) / texel
    colour = rng.integers(0, 256, (n_text, 3))
    length = rng.integers(1, 4, n_text)
    picks = rng.integers(0, len(chars), (n_text, 3))
    thick = rng.uniform(0.08, 0.2, n_text)
    for k in range(n_text):
        scale = height[k] / 22.0  # Hershey simplex capitals are ~22 px tall at scale 1
        text = "".join(chars[picks[k, : length[k]]])
        cv2.putText(img, text, (int(pos[k, 0]), int(pos[k, 1])), cv2.FONT_HERSHEY_SIMPLEX, float(scale),
                    tuple(int(x) for x in colour[k]), max(1, int(height[k] * thick[k])), cv2.LINE_AA)

    grain = 18.0 * _value_noise(rng, (nv, nu), (lv / 0.02, lu / 0.02), 1)
    return np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)


def _bilinear(tex: np.ndarray, st: np.ndarray, texel: float) -> np.ndarray:
    """Sample (Nv, Nu, 3) texture at (N, 2) in-plane metres -> (N, 3) float32."""
    nv, nu = tex.shape[:2]
    x = np.clip(st[:, 0] / texel - 0.5, 0, nu - 1)
    y = np.clip(st[:, 1] / texel - 0.5, 0, nv - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), nu - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), nv - 2)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    t = tex  # gather uint8 texels first; converting the whole texture per call is slow
    top = t[y0, x0] * (1 - fx) + t[y0, x0 + 1] * fx
    bot = t[y0 + 1, x0] * (1 - fx) + t[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bot * fy


def surface_colors(scene: Scene, xyz: np.ndarray, surface_ids: np.ndarray) -> np.ndarray:
    """Shaded texture colour of points on given surfaces.

    Args:
        xyz: (N, 3) world points lying on their surfaces.
        surface_ids: (N,) int surface index per point.
    Returns:
        (N, 3) float32 RGB in [0, 255].
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    sid = np.asarray(surface_ids, dtype=np.int64).reshape(-1)
    out = np.zeros((len(xyz), 3), np.float32)
    present, inverse = np.unique(sid, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(present) + 1))
    for i, k in enumerate(present.tolist()):  # one vectorised pass per surface present
        idx = order[bounds[i] : bounds[i + 1]]
        out[idx] = _bilinear(scene.textures[k], scene.surfaces[k].local(xyz[idx]), scene.texel)
    # View-independent diffuse shading from the point light keeps colours consistent across views.
    normals = np.stack([scene.surfaces[k].normal for k in present.tolist()]).reshape(-1, 3)[inverse.reshape(-1)]
    to_light = np.asarray(scene.light) - xyz
    dist = np.linalg.norm(to_light, axis=1)
    lambert = np.clip((normals * to_light).sum(axis=1) / np.maximum(dist, 1e-9), 0, 1)
    shade = 0.5 + 0.5 * lambert / (1 + 0.03 * dist**2)
    return out * shade[:, None].astype(np.float32)


# ---------------------------------------------------------------------------- ray casting


def cast(scene: Scene, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits of rays ``origins + t * dirs`` (dirs need not be unit).

    Args:
        origins: (N, 3) or (3,) ray origins. dirs: (N, 3) directions.
    Returns:
        t: (N,) float64 hit parameter in units of |dir| (inf on a miss), refined on the hit
           triangle's plane in float64. prim: (N,) int64 triangle index (-1 on a miss).
    """
    import open3d as o3d

    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), dirs.shape)
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    hit = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    t32 = hit["t_hit"].numpy()
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t32)
    prim[~ok] = -1
    t = np.full(len(dirs), np.inf)
    n, off = scene._planes
    n_hit, d_hit = n[prim[ok]], dirs[ok]
    nd = np.einsum("ij,ij->i", n_hit, d_hit)
    no = np.einsum("ij,ij->i", n_hit, origins[ok])
    t_ref = (off[prim[ok]] - no) / np.where(nd == 0, 1, nd)
    # Keep Embree's value where the refinement is ill-conditioned (grazing rays).
    t[ok] = np.where(np.abs(nd) > 1e-9, t_ref, t32[ok])
    return t, prim


@dataclass(frozen=True)
class Rendering:
    """A rendered view. image (H,W,3) uint8 RGB; depth (H,W) float32 camera z in metres (0 on a
    miss); points (H,W,3) float64 world hit points (NaN on a miss); prim_ids (H,W) int64 triangle
    (-1 on a miss); surface_ids (H,W) int64 (-1 on a miss)."""

    image: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    prim_ids: np.ndarray
    surface_ids: np.ndarray


def pixel_rays(camera: Camera, pose: Pose, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """(H*W, 3) world ray directions through pixel centres (+offset px), camera z = 1 units."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    uv = np.stack([u.ravel() + offset[0], v.ravel() + offset[1]], axis=1)
    return camera.unproject(uv) @ pose.R  # R^T d per row


def render(scene: Scene, camera: Camera, pose: Pose, supersample: int = 2, color: bool = True) -> Rendering:
    """Ray-cast a view. Depth/points/ids come from the pixel-centre rays; the colour averages a
    ``supersample`` x ``supersample`` grid of rays per pixel (anti-aliasing). ``color=False``
    skips the texture (a black image) for geometry-only uses."""
    if int(supersample) < 1:
        raise LimlocError(f"render: supersample must be >= 1, got {supersample}")
    H, W = camera.height, camera.width
    c = pose.center
    dirs = pixel_rays(camera, pose)
    t, prim = cast(scene, c, dirs)
    hit = prim >= 0
    points = np.full((H * W, 3), np.nan)
    points[hit] = c + t[hit, None] * dirs[hit]
    # Directions have camera z = 1 (pinhole or not), so t is the camera-frame depth.
    depth = np.where(hit, t, 0.0).astype(np.float32)
    sid = np.where(hit, scene.triangle_surface[np.maximum(prim, 0)], -1)

    k = int(supersample)
    if not color:
        acc = np.zeros((H * W, 3), np.float32)
    elif k == 1:
        acc = np.zeros((H * W, 3), np.float32)
        acc[hit] = surface_colors(scene, points[hit], sid[hit])
    else:
        # All k*k sub-pixel rays in one cast, colours averaged per pixel.
        offs = [((i + 0.5) / k - 0.5, (j + 0.5) / k - 0.5) for j in range(k) for i in range(k)]
        d_s = np.concatenate([pixel_rays(camera, pose, o) for o in offs])
        t_s, p_s = cast(scene, c, d_s)
        h = p_s >= 0
        col = np.zeros((len(d_s), 3), np.float32)
        col[h] = surface_colors(scene, c + t_s[h, None] * d_s[h], scene.triangle_surface[p_s[h]])
        acc = col.reshape(k * k, H * W, 3).mean(axis=0)
    image = np.clip(acc + 0.5, 0, 255).astype(np.uint8)
    return Rendering(
        image.reshape(H, W, 3), depth.reshape(H, W), points.reshape(H, W, 3),
        prim.reshape(H, W), sid.reshape(H, W),
    )


def true_visible_mask(scene: Scene, xyz: np.ndarray, camera: Camera, pose: Pose, tol: float = 0.005,
                      margin_px: float = 0.0) -> np.ndarray:
    """Ground-truth visibility of points from a camera.

    A point is visible when it projects into the image (+margin_px) in front of the camera and
    the first surface hit on the segment from the camera centre towards it is not closer than
    the point's distance minus ``tol`` (metres).

    Args:
        xyz: (N, 3) world points.
    Returns:
        (N,) bool.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    uv, ok = camera.project(pose.transform(xyz))
    ok &= camera.in_image(uv, margin_px)
    vis = np.zeros(len(xyz), bool)
    if ok.any():
        d = xyz[ok] - pose.center
        dist = np.linalg.norm(d, axis=1)
        t, _ = cast(scene, pose.center, d)
        vis[ok] = t * dist >= dist - tol
    return vis


def point_boxes(scene: Scene, xyz: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """(N,) int64 index of the box whose surface each (N, 3) world point lies on (within tol
    metres of the rectangle), -1 for none."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(xyz), -1, np.int64)
    for s in scene.surfaces:
        lu, lv = s.extent
        loc = s.local(xyz)
        on = (np.abs((xyz - s.origin) @ s.normal) <= tol) & (loc[:, 0] >= -tol) & (loc[:, 0] <= lu + tol) \
            & (loc[:, 1] >= -tol) & (loc[:, 1] <= lv + tol)
        out[on & (out < 0)] = s.box
    return out


def occluding_boxes(scene: Scene, xyz: np.ndarray, camera: Camera, pose: Pose) -> np.ndarray:
    """(N,) int64 box of the first surface that the ray from the camera centre towards each (N, 3)
    world point hits (-1 on a miss): for a hidden point, what hides it; for a visible one, its own
    box. A hidden point whose occluder is another box than its own (:func:`point_boxes`) is behind
    another object; otherwise its own box turns it away (a back or side face)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    _, prim = cast(scene, pose.center, xyz - pose.center)
    boxes = np.array([s.box for s in scene.surfaces], np.int64)[scene.triangle_surface]
    return np.where(prim >= 0, boxes[np.maximum(prim, 0)], -1)


def ray_hit_points(scene: Scene, camera: Camera, pose: Pose, uv: np.ndarray) -> np.ndarray:
    """(N, 3) float64 world point where the ray through each (N, 2) pixel coordinate (centres at
    integers) first hits the scene, NaN on a miss."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    d = camera.unproject(uv) @ pose.R
    t, prim = cast(scene, pose.center, d)
    out = pose.center + d * t[:, None]
    out[prim < 0] = np.nan
    return out


def ray_surface_distance(scene: Scene, camera: Camera, pose: Pose, uv: np.ndarray,
                         points_world: np.ndarray) -> np.ndarray:
    """How far lifted points lie from the surface their keypoints' rays actually hit.

    Args:
        uv: (N, 2) pixel coordinates (centres at integers), e.g. keypoints.
        points_world: (N, 3) the points lifted for them.
    Returns:
        (N,) float64 distance in metres from each point to the plane of the first surface hit by
        the ray through its pixel coordinates (inf where the ray hits nothing).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if len(uv) != len(pts):
        raise LimlocError(f"ray_surface_distance: {len(uv)} pixels but {len(pts)} points")
    out = np.full(len(uv), np.inf)
    if not len(uv):
        return out
    _, prim = cast(scene, pose.center, camera.unproject(uv) @ pose.R)
    hit = prim >= 0
    n, off = scene._planes
    out[hit] = np.abs(np.einsum("ij,ij->i", pts[hit], n[prim[hit]]) - off[prim[hit]])
    return out


# ---------------------------------------------------------------------------- LiDAR cloud


def sample_surface_points(scene, spacing: float | None = 0.01, count: int | None = None,
                          seed: int = 0, noise: float = 0.0, return_surface: bool = False):
    """A LiDAR-like cloud of surface samples.

    For a :class:`Scene`: stratified (jittered-grid) samples, exactly one point per
    ``spacing`` x ``spacing`` cell of every sampled surface; points inside another solid box
    (faces resting on each other, the floor under a box) are dropped. For any other triangle
    mesh (an object with ``vertices`` (V,3) and ``faces`` (F,3), e.g. trimesh): area-weighted
    uniform random samples, area / spacing**2 of them. ``count`` (total points) overrides
    ``spacing``. ``noise`` adds isotropic Gaussian noise (metres); 0 keeps the geometry exact.

    Returns:
        xyz (N, 3) float64; with return_surface also (N,) int64 surface (Scene) or face ids.
    """
    if count is not None and int(count) <= 0:
        raise LimlocError(f"sample_surface_points: count must be positive, got {count}")
    if count is None and (spacing is None or not spacing > 0):
        raise LimlocError(f"sample_surface_points: spacing must be positive, got {spacing}")
    if isinstance(scene, Scene):
        xyz, sid = _sample_scene(scene, spacing, count, seed)
    elif hasattr(scene, "vertices") and hasattr(scene, "faces"):
        xyz, sid = _sample_mesh(np.asarray(scene.vertices, np.float64), np.asarray(scene.faces, np.int64),
                                spacing, count, seed)
    else:
        raise LimlocError(f"sample_surface_points: expected a Scene or a triangle mesh, got {type(scene).__name__}")
    if noise > 0:
        xyz = xyz + np.random.default_rng([seed, 1 << 20]).normal(0, noise, xyz.shape)
    return (xyz, sid) if return_surface else xyz


def _sample_scene(scene: Scene, spacing: float | None, count: int | None, seed: int):
    surfs = [k for k, s in enumerate(scene.surfaces) if s.sampled]
    if count is not None:
        spacing = float(np.sqrt(sum(scene.surfaces[k].area for k in surfs) / int(count)))
    pts, ids = [], []
    for k in surfs:  # one vectorised grid per surface
        s = scene.surfaces[k]
        rng = np.random.default_rng([seed, k])
        lu, lv = s.extent
        nu, nv = max(1, int(round(lu / spacing))), max(1, int(round(lv / spacing)))
        a, b = np.meshgrid(np.arange(nu), np.arange(nv))
        a = (a.ravel() + rng.uniform(0, 1, a.size)) / nu
        b = (b.ravel() + rng.uniform(0, 1, b.size)) / nv
        p = s.origin + a[:, None] * s.u + b[:, None] * s.v
        keep = np.ones(len(p), bool)
        for j, box in enumerate(scene.boxes):
            if j != s.box and not box.inward:
                keep &= ~box.contains(p)
        pts.append(p[keep])
        ids.append(np.full(int(keep.sum()), k, np.int64))
    return np.concatenate(pts), np.concatenate(ids)


def _sample_mesh(vertices: np.ndarray, faces: np.ndarray, spacing: float | None, count: int | None, seed: int):
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or not len(faces):
        raise LimlocError(f"sample_surface_points: mesh needs (V,3) vertices and (F,3) faces, got "
                          f"{vertices.shape} and {faces.shape}")
    tri = vertices[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = int(count) if count is not None else int(round(area.sum() / spacing**2))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = rng.uniform(0, 1, (2, n))
    flip = r1 + r2 > 1  # fold the unit square onto the triangle
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    t = tri[face]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0]), face


def sample_cloud(scene: Scene, spacing: float = 0.01, seed: int = 0,
                 noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (N,3) float64, rgb (N,3) uint8): surface samples coloured by the same texture."""
    xyz, sid = sample_surface_points(scene, spacing, seed=seed, return_surface=True)
    rgb = np.clip(surface_colors(scene, xyz, sid) + 0.5, 0, 255).astype(np.uint8)
    if noise > 0:  # colours from the exact surface point, then the range noise
        xyz = xyz + np.random.default_rng([seed, 1 << 20]).normal(0, noise, xyz.shape)
    return xyz, rgb


# ---------------------------------------------------------------------------- poses


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> Pose:
    """cam_from_world for a camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    eye, target, up = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    f = target - eye
    if np.linalg.norm(f) < 1e-12:
        raise LimlocError("look_at: eye and target coincide")
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:
        raise LimlocError("look_at: viewing direction is parallel to up")
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return Pose(R, -R @ eye)


def yaw_pitch_pose(eye, yaw_deg: float, pitch_deg: float) -> Pose:
    """Camera at eye, heading yaw (about world z, from +x) and pitch (up positive)."""
    y, p = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    f = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
    return look_at(eye, np.asarray(eye, dtype=np.float64) + f)


def perturb_pose(pose: Pose, dt_m: float, dr_deg: float, seed: int = 0) -> Pose:
    """``pose`` moved by exactly dt_m (camera centre, random direction) and turned by exactly
    dr_deg (about a random axis through the centre): a registration error of known size."""
    rng = np.random.default_rng(seed)
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift *= dt_m / np.linalg.norm(shift)
    a = np.deg2rad(dr_deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    dR = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K  # Rodrigues
    R = dR @ pose.R
    return Pose(R, -R @ (pose.center + shift))


def write_perturbed_dataset(src: str | os.PathLike, out: str | os.PathLike,
                            perturb: dict[str, tuple[float, float]], seed: int = 0) -> Path:
    """A copy of a native dataset whose listed reference poses carry known errors.

    perturb: {reference name: (dt_m, dr_deg)} applied with :func:`perturb_pose` (seeded per name).
    Images, depth maps and the cloud are linked (:func:`limloc.dataset.write_with_reference_poses`);
    the true extrinsics go to ``reference/extrinsics_true.json`` beside the perturbed ones.
    """
    import zlib

    from .dataset import load_dataset, write_with_reference_poses

    src = Path(src)
    refs = {v.name: v.pose for v in load_dataset(src, check_images=False).references}
    unknown = sorted(set(perturb) - set(refs))
    if unknown:
        raise LimlocError(f"{src}: no reference named {unknown[0]!r} to perturb")
    moved = {n: perturb_pose(refs[n], dt, dr, seed=seed + zlib.crc32(n.encode())) for n, (dt, dr) in perturb.items()}
    true = (src / "reference" / "extrinsics.json").read_text()
    return write_with_reference_poses(src, out, moved, {"reference/extrinsics_true.json": true})


def write_offset_dataset(src: str | os.PathLike, out: str | os.PathLike, dt_m: float, dr_deg: float,
                         seed: int = 0) -> tuple[Path, Pose]:
    """A copy of a native dataset whose reference poses are a sensor's: every true camera pose T
    is recorded as ``E @ T`` with one error E (camera centre moved by exactly dt_m, turned by
    exactly dr_deg), as when a camera's calibration to the posed sensor is off.

    Returns (the dataset, E). The camera-from-sensor offset that repairs it is ``E.inverse()``;
    the true extrinsics go to ``reference/extrinsics_true.json``.
    """
    from .dataset import load_dataset, write_with_reference_poses

    src = Path(src)
    error = perturb_pose(Pose.identity(), dt_m, dr_deg, seed=seed)
    refs = {v.name: v.pose for v in load_dataset(src, check_images=False).references}
    true = (src / "reference" / "extrinsics.json").read_text()
    out = write_with_reference_poses(src, out, {n: error @ p for n, p in refs.items()},
                                     {"reference/extrinsics_true.json": true})
    return out, error


def write_shifted_dataset(src: str | os.PathLike, out: str | os.PathLike, shift) -> Path:
    """A copy of a native dataset moved by ``shift`` (3,) metres: cloud, reference and query poses
    (as a capture in a projected or ECEF frame, far from the frame's origin). Images and depth
    maps are linked."""
    from .atomic import atomic_directory
    from .cloud import save_cloud
    from .dataset import SPLITS, load_dataset

    src, shift = Path(src).resolve(), np.asarray(shift, dtype=np.float64).reshape(3)
    pc = load_dataset(src, check_images=False).cloud
    with atomic_directory(out, False) as tmp:
        for split in SPLITS:
            if not (src / split).is_dir():
                continue
            (tmp / split).mkdir()
            for sub in ("images", "depth"):
                if (src / split / sub).is_dir():
                    (tmp / split / sub).symlink_to(src / split / sub)
            (tmp / split / "intrinsics.json").write_text((src / split / "intrinsics.json").read_text())
            extr = src / split / "extrinsics.json"
            if extr.is_file():
                data = json.loads(extr.read_text())
                for entry in data.values():
                    T = np.asarray(entry["world_from_cam"], dtype=np.float64)
                    T[:3, 3] += shift
                    entry["world_from_cam"] = T.tolist()
                (tmp / split / "extrinsics.json").write_text(json.dumps(data, indent=1))
        save_cloud(tmp / "pointcloud.ply", pc.xyz + shift, pc.rgb)
    return Path(out)


# ---------------------------------------------------------------------------- demo scene


def make_room_scene(seed: int = DEMO_SEED, size: tuple[float, float, float] = (6.0, 4.0, 3.0),
                    mezzanine: bool = True, clutter: bool = True) -> Scene:
    """The demo room: textured shell, a free-standing partition, a mezzanine slab on a column
    with crates on top (hidden from cameras below), and boxes on the floor.

    Layout is fixed for the default size (x in [0, 6], y in [0, 4], z up from the floor at 0);
    the seed only changes the textures.
    """
    X, Y, Z = (float(v) for v in size)
    if X < 6 or Y < 4 or Z < 2.8:
        raise LimlocError(f"make_room_scene: size must be at least 6 x 4 x 2.8 m, got {list(size)}")
    boxes = [
        Box("room", (X / 2, Y / 2, Z / 2), (X, Y, Z), inward=True),
        # Free-standing partition: occludes the east half from the west half and vice versa.
        Box("partition", (3.0, 1.45, 1.05), (0.12, 2.3, 2.1), skip_faces=("-z",)),
    ]
    if mezzanine:
        boxes += [
            Box("mezzanine", (5.15, 1.1, 2.125), (1.7, 2.2, 0.15), skip_faces=("+x", "-y")),
            Box("column", (4.375, 2.125, 1.025), (0.15, 0.15, 2.05), skip_faces=("-z", "+z")),
            Box("mezz_crate", (5.3, 0.8, 2.4), (0.6, 0.5, 0.4), yaw_deg=8, skip_faces=("-z",)),
            Box("mezz_box", (4.85, 1.7, 2.35), (0.4, 0.4, 0.3), yaw_deg=20, skip_faces=("-z",)),
        ]
    if clutter:
        boxes += [
            Box("crate_a", (0.6, 3.4, 0.3), (0.8, 0.6, 0.6), yaw_deg=10, skip_faces=("-z",)),
            Box("crate_b", (0.6, 3.4, 0.8), (0.5, 0.4, 0.4), yaw_deg=25, skip_faces=("-z",)),
            Box("cabinet", (1.5, 0.25, 0.6), (1.0, 0.5, 1.2), skip_faces=("-z", "-y")),
            Box("box_c", (2.25, 2.0, 0.25), (0.5, 0.5, 0.5), yaw_deg=35, skip_faces=("-z",)),
            Box("box_d", (3.7, 0.6, 0.35), (0.6, 0.7, 0.7), yaw_deg=-15, skip_faces=("-z",)),
            Box("box_e", (5.5, 1.6, 0.4), (0.6, 0.6, 0.8), skip_faces=("-z",)),
            Box("shelf", (5.75, 3.2, 0.9), (0.5, 1.2, 1.8), skip_faces=("-z", "+x")),
            Box("low_box", (4.2, 3.5, 0.2), (0.7, 0.5, 0.4), yaw_deg=5, skip_faces=("-z",)),
        ]
    return Scene(tuple(boxes), seed, light=(X / 2, Y / 2, Z - 0.2))


# Walking path through the demo room (x, y), west half -> passage -> east half under the slab.
_DEMO_PATH = np.array([
    [0.9, 1.3], [1.0, 2.4], [1.8, 3.05], [2.8, 3.25], [3.6, 3.0], [4.6, 2.75],
    [5.0, 1.9], [4.8, 1.0], [3.9, 1.5],
])


def _resample_path(waypoints: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points evenly by arc length on a polyline (cell centres), with headings in degrees."""
    seg = np.diff(waypoints, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    s = (np.arange(n) + 0.5) / n * cum[-1]
    xy = np.stack([np.interp(s, cum, waypoints[:, 0]), np.interp(s, cum, waypoints[:, 1])], axis=1)
    # Smooth headings: direction between points a little ahead and behind.
    ds = 0.35
    a = np.stack([np.interp(s + ds, cum, waypoints[:, i]) - np.interp(s - ds, cum, waypoints[:, i]) for i in (0, 1)])
    return xy, np.degrees(np.arctan2(a[1], a[0]))


def _open_yaw(scene: Scene, eye: np.ndarray, yaw: float, pitch: float, min_depth: float) -> float:
    """The yaw nearest to ``yaw`` (20 degree steps) whose view has a median depth of at least
    min_depth, so views look across the room rather than into a nearby wall."""
    probe = Camera("PINHOLE", 16, 12, (12.5, 12.5, 8.0, 6.0))  # the demo camera's field of view
    best, best_depth = yaw, -1.0
    for d in (0, 20, -20, 40, -40, 60, -60, 80, -80, 100, -100):
        pose = yaw_pitch_pose(eye, yaw + d, pitch)
        t, _ = cast(scene, pose.center, pixel_rays(probe, pose))
        depth = float(np.median(t))
        if depth >= min_depth:
            return yaw + d
        if depth > best_depth:
            best, best_depth = yaw + d, depth
    return best


def demo_poses(scene: Scene | None = None, n_ref: int = DEMO_N_REF,
               n_query: int = DEMO_N_QUERY) -> tuple[list[Pose], list[Pose]]:
    """Reference poses along the walking path looking in varied directions, and query poses
    between them (shifted along the path, offset sideways and in height, turned a little)."""
    scene = make_room_scene() if scene is None else scene
    xy, heading = _resample_path(_DEMO_PATH, n_ref)
    k = np.arange(n_ref)
    pitch = -8.0 + 12.0 * np.sin(2 * np.pi * k / 5.0)
    z = 1.5 + 0.12 * np.sin(2 * np.pi * k / 4.0)
    eyes = np.concatenate([xy, z[:, None]], axis=1)
    yaw = heading + 55.0 * np.sin(2 * np.pi * k / 6.5)
    yaw = np.array([_open_yaw(scene, e, a, p, 1.8) for e, a, p in zip(eyes, yaw, pitch)])
    refs = [yaw_pitch_pose(e, a, p) for e, a, p in zip(eyes, yaw, pitch)]

    # Queries sit between consecutive references, with deterministic perturbations.
    pos = (np.arange(n_query) + 0.5) * (n_ref - 1) / n_query  # fractional reference index
    i0 = np.floor(pos).astype(int)
    frac = np.clip(pos - i0, 0.3, 0.7)
    j = np.arange(n_query)
    qxy = xy[i0] * (1 - frac[:, None]) + xy[i0 + 1] * frac[:, None]
    side = np.stack([-np.sin(np.deg2rad(heading[i0])), np.cos(np.deg2rad(heading[i0]))], axis=1)
    qxy = qxy + (0.1 * np.where(j % 2 == 0, 1.0, -1.0))[:, None] * side
    qz = z[i0] * (1 - frac) + z[i0 + 1] * frac + 0.05 * np.cos(j)
    dyaw = (yaw[i0 + 1] - yaw[i0] + 180) % 360 - 180
    qyaw = yaw[i0] + frac * dyaw + 7.0 * np.sin(1.7 * j)
    qpitch = pitch[i0] * (1 - frac) + pitch[i0 + 1] * frac + 4.0 * np.cos(2.3 * j)
    queries = [yaw_pitch_pose([x, y, zz], a, p) for (x, y), zz, a, p in zip(qxy, qz, qyaw, qpitch)]
    return refs, queries


def write_views(w, scene: Scene, camera: Camera, ref_poses: list[Pose], query_poses: list[Pose],
                supersample: int = 2, jpeg_quality: int = 95, digits: int = 3, progress: bool = False) -> None:
    """Render references ``ref_NNN.jpg`` and queries ``query_NNN.jpg`` (``digits`` wide) into a
    limloc.dataset.DatasetWriter: JPEG images, exact depth maps, intrinsics and poses."""
    import cv2

    for split, prefix, poses in (("reference", "ref", ref_poses), ("query", "query", query_poses)):
        for i, pose in enumerate(poses):
            name = f"{prefix}_{i:0{int(digits)}d}.jpg"
            r = render(scene, camera, pose, supersample)
            ok = cv2.imwrite(str(w.image_path(split, name)), cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR),
                             [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                raise LimlocError(f"{w.image_path(split, name)}: could not write image")
            w.write_depth(split, name, r.depth)
            w.add_view(split, name, camera, pose)
            if progress:
                print(f"rendered {split}/{name}", file=sys.stderr)


def write_scene_dataset(out: str | os.PathLike, scene: Scene, ref_poses: list[Pose], query_poses: list[Pose],
                        camera: Camera, cloud_spacing: float = 0.01, seed: int = 0, overwrite: bool = False,
                        jpeg_quality: int = 95, supersample: int = 2, progress: bool = False) -> Path:
    """Render a dataset in the native format (see limloc.dataset) with exact ground truth.

    Writes JPEG images, uint16 millimetre depth PNGs for references and queries, intrinsics and
    extrinsics (query poses as ground truth), pointcloud.ply and scene.json (the geometry).
    """
    from .cloud import save_cloud
    from .dataset import DatasetWriter

    if not ref_poses:
        raise LimlocError("write_scene_dataset: needs at least one reference pose")
    with DatasetWriter(out, overwrite=overwrite) as w:
        write_views(w, scene, camera, ref_poses, query_poses, supersample, jpeg_quality, progress=progress)
        xyz, rgb = sample_cloud(scene, cloud_spacing, seed)
        save_cloud(w.cloud_path(), xyz, rgb)
        save_scene(w.tmp / "scene.json", scene)
        return w.commit()


def write_demo_scene(out: str | os.PathLike, overwrite: bool = False, progress: bool = False) -> Path:
    """Regenerate the embedded demo dataset (deterministic)."""
    scene = make_room_scene(DEMO_SEED)
    refs, queries = demo_poses(scene)
    return write_scene_dataset(out, scene, refs, queries, DEMO_CAMERA,
                               DEMO_CLOUD_SPACING, DEMO_SEED, overwrite=overwrite, progress=progress)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m limloc.synthetic", description=__doc__.split("\n")[0])
    p.add_argument("--demo", metavar="OUT", required=True, help="write the demo dataset to OUT")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    args = p.parse_args(argv)
    try:
        out = write_demo_scene(args.demo, overwrite=args.overwrite, progress=True)
    except LimlocError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
