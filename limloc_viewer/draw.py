"""Pure drawing helpers: colours, the reference panel image (cv2), poses as viser wants them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from limloc.camera import Camera, Pose

from limloc.fates import FATE_REMOVED, FATES
from limloc.qa import RESIDUAL_FULL_PX, arrow_pick, arrow_scale

# RGB colours, one meaning each (LEGEND). Keypoints are coloured by their fate (limloc.fates); a
# frustum point removed by visibility has the colour of the fate it causes.
KEPT = (200, 200, 200)
REMOVED = (100, 100, 100)
SELECTED = (255, 150, 0)
RETRIEVED = (0, 210, 210)
QUERY_GT = (120, 220, 120)
QUERY_EST = (220, 40, 200)
VISIBLE = (70, 130, 255)
HIDDEN = FATE_REMOVED.color
RAY = (255, 255, 255)
MAP_POINT = (255, 150, 0)
GROUND_TRUTH = (0, 230, 230)
INLIER = QUERY_EST
RAY_NEAR_PX = 3.0  # frustum points this close to a picked keypoint's ray are drawn with it
LEGEND = (
    (KEPT, "reference frustum"), (REMOVED, "reference removed by RIR"), (SELECTED, "selected reference"),
    (RETRIEVED, "retrieved for the last query"), (QUERY_GT, "query, ground-truth pose"),
    (QUERY_EST, "query, estimated pose and its PnP inliers"), (VISIBLE, "frustum point kept by visibility"),
    (HIDDEN, "frustum point removed by visibility"), (RAY, "picked keypoint's ray / the cloud point it took"),
    (MAP_POINT, "its 3D point in the map"), (GROUND_TRUTH, "the depth ground truth's surface on its ray"),
)
PANEL_MAX_WIDTH = 640


def _swatch(color) -> str:
    return f"<span style='color:rgb{tuple(color)}'>&#9679;</span>"


def fate_legend_md() -> str:
    """The keypoint colours (limloc.fates), for the panel."""
    return " ".join(f"{_swatch(f.color)} {f.key}" for f in FATES)


def scene_legend_md() -> str:
    """Every colour of the 3D view."""
    return "\n".join(f"- {_swatch(c)} {label}" for c, label in LEGEND)


def wxyz_position(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """A cam_from_world pose as viser's node transform (world_from_cam: wxyz quaternion, position)."""
    import viser.transforms as tf

    return tf.SO3.from_matrix(pose.R.T).wxyz, pose.center


def height_colors(xyz: np.ndarray, up_axis: int = 2) -> np.ndarray:
    """(N, 3) uint8 colours by height, for clouds without colour."""
    import cv2

    z = xyz[:, up_axis]
    lo, hi = np.percentile(z, [1, 99]) if len(z) else (0.0, 1.0)
    t = np.clip((z - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(t[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1].copy()


def depth_range(*depths: np.ndarray) -> tuple[float, float]:
    """(lo, hi) metres: the 2nd and 98th percentiles of the non-empty depths of all given maps."""
    vals = np.concatenate([d[d > 0].ravel() for d in depths if d is not None] + [np.zeros(0, np.float32)])
    if not len(vals):
        return 0.0, 1.0
    lo, hi = np.percentile(vals, [2, 98])
    return float(lo), float(max(hi, lo + 1e-6))


def depth_colormap(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) depth (0 empty) -> (H, W, 3) uint8 RGB turbo colours, near red, far blue (range
    [lo, hi] metres, default :func:`depth_range`); empty pixels black."""
    import cv2

    occ = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not occ.any():
        return out
    if lo is None or hi is None:
        lo, hi = depth_range(depth)
    t = 255 - np.clip((depth - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    out[:] = cv2.applyColorMap(t, cv2.COLORMAP_TURBO)[..., ::-1]
    out[~occ] = 0
    return out


ERROR_FULL_M = 0.10  # the error heat map saturates here
NO_DATA = (60, 60, 60)
LAYERS = ("photo", "virtual depth", "depth ground truth", "depth error")


def error_colormap(depth: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: |virtual depth - ground truth| from black (0) to yellow (ERROR_FULL_M and
    more, inferno); grey where either has no depth."""
    import cv2

    both = (depth > 0) & (gt > 0)
    err = np.abs(depth.astype(np.float64) - gt)
    t = np.clip(err / ERROR_FULL_M * 255, 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(t, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    out[~both] = NO_DATA
    return out


class _Layers(dict):
    """Inspector layers, the ground-truth ones made on first use (two colour maps per redraw otherwise)."""

    def __init__(self, eager: dict, lazy: dict):
        super().__init__(eager)
        self._lazy = lazy

    def __contains__(self, name) -> bool:
        return dict.__contains__(self, name) or name in self._lazy

    def __missing__(self, name):
        if name not in self._lazy:
            raise KeyError(name)
        layer = self[name] = self._lazy.pop(name)()
        return layer


@dataclass(frozen=True)
class PanelLayers:
    """What the inspector composes for one reference view, built once; layer, blend and selection are cheap.

    layers: {LAYERS name: (h, w, 3) RGB} scaled to the panel (the photo, the virtual image's depth,
    the depth ground truth in the same colour range, the depth error); occupied: (h, w) bool, the
    virtual image's drawn pixels. marks, marked: keypoints drawn by fate and where they are.
    kp: (N, 2) int32 keypoint positions in cv2's shifted panel coordinates. scale: panel / image.
    depth_lo, depth_hi: the depth colour range in metres.
    """

    layers: dict
    occupied: np.ndarray
    marks: np.ndarray
    marked: np.ndarray
    kp: np.ndarray
    scale: float
    depth_lo: float
    depth_hi: float

    @property
    def image(self) -> np.ndarray:
        return self.layers["photo"]


def panel_layers(image: np.ndarray, depth: np.ndarray, keypoints: np.ndarray, fates: np.ndarray,
                 gt_depth: np.ndarray | None = None) -> PanelLayers:
    """Layers of the inspector.

    Args:
        image: (H, W, 3) uint8 RGB. depth: (H, W) virtual-image depth, 0 empty.
        keypoints: (N, 2) pixel coordinates (centres at integers). fates: (N,) limloc.fates ids.
        gt_depth: (H, W) depth ground truth in metres (0 unknown), or None.
    """
    import cv2

    scale = min(1.0, PANEL_MAX_WIDTH / image.shape[1])
    size = (int(round(image.shape[1] * scale)), int(round(image.shape[0] * scale)))

    def fit(layer: np.ndarray, photo: bool = False) -> np.ndarray:
        """A layer at panel size: the photo averaged, colour maps by nearest pixel (no mixed colours)."""
        if scale == 1.0:
            return layer
        return cv2.resize(layer, size, interpolation=cv2.INTER_AREA if photo else cv2.INTER_NEAREST)

    lo, hi = depth_range(depth, gt_depth)
    lazy = {}
    if gt_depth is not None:
        lazy["depth ground truth"] = lambda: fit(depth_colormap(gt_depth, lo, hi))
        lazy["depth error"] = lambda: fit(error_colormap(depth, gt_depth))
    layers = _Layers({"photo": fit(image, photo=True), "virtual depth": fit(depth_colormap(depth, lo, hi))}, lazy)
    occupied = depth > 0
    if scale < 1.0:
        occupied = cv2.resize(occupied.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    # Keypoints go in with 2 fractional bits (cv2's shift) for sub-pixel placement.
    kp = np.round(((np.asarray(keypoints, np.float64) + 0.5) * scale - 0.5) * 4).astype(np.int32)
    marks = np.zeros_like(layers["photo"])
    for f in FATES:
        for (u, v) in kp[fates == f.id]:
            cv2.circle(marks, (int(u), int(v)), 12, f.color, 1, cv2.LINE_AA, shift=2)
    return PanelLayers(layers, occupied, marks, marks.any(axis=2), kp, scale, lo, hi)


def compose_panel(layers: PanelLayers, blend: float, selected: int | None = None, layer: str = "photo",
                  keypoints: bool = True) -> np.ndarray:
    """One inspector layer (the photo with the virtual image's depth blended over it, 0..1; or a
    depth / error layer), keypoints by fate on top, the selected one ringed."""
    import cv2

    if layer not in layers.layers:
        layer = "photo"
    out = layers.layers[layer].copy()
    a = float(np.clip(blend, 0.0, 1.0))
    if layer == "photo" and a > 0:
        mixed = cv2.addWeighted(layers.image, 1.0 - a, layers.layers["virtual depth"], a, 0.0)
        out[layers.occupied] = mixed[layers.occupied]
    if keypoints:
        out[layers.marked] = layers.marks[layers.marked]
    if selected is not None and 0 <= selected < len(layers.kp):
        u, v = (int(x) for x in layers.kp[selected])
        cv2.circle(out, (u, v), 36, (255, 255, 255), 2, cv2.LINE_AA, shift=2)
        cv2.circle(out, (u, v), 44, (0, 0, 0), 1, cv2.LINE_AA, shift=2)
    return out


def colour_bar_md(layers: PanelLayers, layer: str) -> str:
    """What the colours of an inspector layer mean."""
    if layer in ("photo", "virtual depth", "depth ground truth"):
        return (f"depth: <span style='color:rgb(200,30,20)'>&#9632;</span> {layers.depth_lo:.2f} m (near) … "
                f"<span style='color:rgb(40,60,200)'>&#9632;</span> {layers.depth_hi:.2f} m (far); black: no point")
    return (f"|virtual depth - ground truth|: black 0 … yellow {100 * ERROR_FULL_M:.0f} cm and more; "
            "grey: no depth in one of them")


def panel_image(image: np.ndarray, depth: np.ndarray, blend: float, keypoints: np.ndarray,
                fates: np.ndarray, selected: int | None = None) -> np.ndarray:
    """panel_layers + compose_panel in one call."""
    return compose_panel(panel_layers(image, depth, keypoints, fates), blend, selected)


def thumbnail(image: np.ndarray, width: int = 96) -> np.ndarray:
    import cv2

    s = width / image.shape[1]
    return cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)


def image_plane_points(camera: Camera, pose: Pose, uv: np.ndarray, depth: float) -> np.ndarray:
    """(K, 2) pixels -> (K, 3) world points on the plane z = depth in front of the camera."""
    rays = camera.unproject(uv)
    return (rays * depth - pose.t) @ pose.R


def image_plane(camera: Camera, pose: Pose, depth: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Where a camera's image lies at ``depth`` metres in front of it, as a viser image node.

    Returns:
        (wxyz, position, width m, height m): the node's world orientation (its +X the image's
        right, +Y the image's up, facing the camera) and the image centre; exact for pinhole
        cameras, the undistorted approximation otherwise.
    """
    import viser.transforms as tf

    w, h = camera.size
    fx, fy = camera.focal_lengths
    centre = camera.unproject(np.array([[(w - 1) / 2.0, (h - 1) / 2.0]]))[0] * depth
    # Local axes in the camera frame: x right, y up (-y), z towards the camera (-z).
    world_from_local = pose.R.T @ np.diag([1.0, -1.0, -1.0])
    position = (centre - pose.t) @ pose.R
    return tf.SO3.from_matrix(world_from_local).wxyz, position, depth * w / fx, depth * h / fy


def ray_pixel(camera: Camera, pose: Pose, depth: float, origin, direction) -> tuple[float, float] | None:
    """The pixel (centres at integers) where a world ray meets the image plane at ``depth`` (a click
    on :func:`image_plane`'s node), or None when it misses the image."""
    o = pose.transform(np.asarray(origin, np.float64)[None])[0]
    d = np.asarray(direction, np.float64) @ pose.R.T
    if abs(d[2]) < 1e-12:
        return None
    t = (depth - o[2]) / d[2]
    if t <= 0:
        return None
    uv, ok = camera.project((o + t * d)[None])
    if not ok[0] or not camera.in_image(uv)[0]:
        return None
    return float(uv[0, 0]), float(uv[0, 1])


def bbox_segments(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(12, 2, 3) edges of an axis-aligned box."""
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.stack([c[[a, b]] for a, b in edges])


# ---------------------------------------------------------------------------- map QA

QA_GOOD = (40, 200, 80)
QA_MID = (255, 215, 0)
QA_BAD = (230, 40, 40)
QA_ARROWS = 400  # most arrows drawn on the inspector (evenly picked, as under limloc qa's worst/)


def qa_color(consistency_px: float | None) -> tuple[int, int, int]:
    """A reference's frustum colour by its QA score: green at 0 px, yellow at half of
    RESIDUAL_FULL_PX, red at it and above; grey when not scored."""
    if consistency_px is None:
        return KEPT
    a = float(np.clip(consistency_px / RESIDUAL_FULL_PX, 0.0, 1.0))
    lo, hi, t = (QA_GOOD, QA_MID, 2 * a) if a < 0.5 else (QA_MID, QA_BAD, 2 * a - 1)
    return tuple(int(round(x + t * (y - x))) for x, y in zip(lo, hi))


def qa_legend_md(qa: dict) -> str:
    """The frustum colours of the QA and the score's distribution."""
    s = qa.get("summary", {})
    dist = (f"; median {s['consistency_px_p50']:.2f} px, p90 {s['consistency_px_p90']:.2f} px over {s['scored']} images"
            if s.get("scored") else "")
    return (f"frustums by consistency_px: {_swatch(QA_GOOD)} 0 px … {_swatch(QA_MID)} {RESIDUAL_FULL_PX / 2:g} px … "
            f"{_swatch(QA_BAD)} {RESIDUAL_FULL_PX:g} px and more; {_swatch(KEPT)} not scored{dist}. Worst first:")


def residual_arrow_scale(residual_px: np.ndarray) -> float:
    """The lengthening the inspector's arrows get (limloc.qa.arrow_scale over the drawn arrows)."""
    return arrow_scale(residual_px[arrow_pick(len(residual_px), QA_ARROWS)])


def residual_overlay(image: np.ndarray, scale: float, keypoints: np.ndarray, vectors: np.ndarray,
                     residual_px: np.ndarray) -> np.ndarray:
    """The inspector image with QA residual arrows: from each keypoint towards where its neighbours'
    matched lifted points project, lengthened as under limloc qa's worst/ (limloc.qa.arrow_scale),
    coloured by residual (green 0 ... red RESIDUAL_FULL_PX). ``scale``: panel pixels per image pixel.

    Args:
        image: (h, w, 3) uint8 inspector image (not modified).
        keypoints, vectors: (K, 2) image pixels (centres at integers); residual_px: (K,).
    """
    import cv2

    out = image.copy()
    pick = arrow_pick(len(keypoints), QA_ARROWS)
    k, d, r = keypoints[pick], vectors[pick], residual_px[pick]
    grow = residual_arrow_scale(residual_px)
    p0 = np.round(((k + 0.5) * scale - 0.5) * 4).astype(np.int32)
    p1 = np.round(((k + grow * d + 0.5) * scale - 0.5) * 4).astype(np.int32)
    for a, b, e in zip(p0, p1, r):
        cv2.arrowedLine(out, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), qa_color(float(e)), 1, cv2.LINE_AA,
                        shift=2, tipLength=0.25)
    return out
