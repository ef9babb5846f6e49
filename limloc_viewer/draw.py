"""Pure drawing helpers: colours, the reference panel image (cv2), poses as viser wants them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from limloc.camera import Camera, Pose

from limloc.fates import FATE_REMOVED, FATES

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


def depth_colormap(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth (0 empty) -> (H, W, 3) uint8 RGB turbo colours, near red, far blue."""
    import cv2

    occ = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not occ.any():
        return out
    lo, hi = np.percentile(depth[occ], [2, 98])
    t = 255 - np.clip((depth - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    out[:] = cv2.applyColorMap(t, cv2.COLORMAP_TURBO)[..., ::-1]
    out[~occ] = 0
    return out


@dataclass(frozen=True)
class PanelLayers:
    """What the panel composes for one reference view, built once; blend and selection are cheap.

    image: (h, w, 3) reference image (scaled to the panel). depth_rgb: its virtual image's depth
    colours, occupied: (h, w) bool. marks, marked: keypoints drawn by fate and where they are.
    kp: (N, 2) int32 keypoint positions in cv2's shifted panel coordinates.
    """

    image: np.ndarray
    depth_rgb: np.ndarray
    occupied: np.ndarray
    marks: np.ndarray
    marked: np.ndarray
    kp: np.ndarray


def panel_layers(image: np.ndarray, depth: np.ndarray, keypoints: np.ndarray, fates: np.ndarray) -> PanelLayers:
    """Layers of the reference panel.

    Args:
        image: (H, W, 3) uint8 RGB. depth: (H, W) virtual-image depth, 0 empty.
        keypoints: (N, 2) pixel coordinates (centres at integers). fates: (N,) limloc.fates ids.
    """
    import cv2

    scale = min(1.0, PANEL_MAX_WIDTH / image.shape[1])
    depth_rgb = depth_colormap(depth)
    occupied = depth > 0
    if scale < 1.0:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        size = (image.shape[1], image.shape[0])
        depth_rgb = cv2.resize(depth_rgb, size, interpolation=cv2.INTER_NEAREST)
        occupied = cv2.resize(occupied.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    # Keypoints go in with 2 fractional bits (cv2's shift) for sub-pixel placement.
    kp = np.round(((np.asarray(keypoints, np.float64) + 0.5) * scale - 0.5) * 4).astype(np.int32)
    marks = np.zeros_like(image)
    for f in FATES:
        for (u, v) in kp[fates == f.id]:
            cv2.circle(marks, (int(u), int(v)), 12, f.color, 1, cv2.LINE_AA, shift=2)
    return PanelLayers(image, depth_rgb, occupied, marks, marks.any(axis=2), kp)


def compose_panel(layers: PanelLayers, blend: float, selected: int | None = None) -> np.ndarray:
    """The reference image, the virtual image's depth blended over it (0..1), keypoints by fate."""
    import cv2

    a = float(np.clip(blend, 0.0, 1.0))
    out = layers.image.copy()
    if a > 0:
        mixed = cv2.addWeighted(layers.image, 1.0 - a, layers.depth_rgb, a, 0.0)
        out[layers.occupied] = mixed[layers.occupied]
    out[layers.marked] = layers.marks[layers.marked]
    if selected is not None and 0 <= selected < len(layers.kp):
        u, v = (int(x) for x in layers.kp[selected])
        cv2.circle(out, (u, v), 36, (255, 255, 255), 2, cv2.LINE_AA, shift=2)
        cv2.circle(out, (u, v), 44, (0, 0, 0), 1, cv2.LINE_AA, shift=2)
    return out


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


def bbox_segments(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(12, 2, 3) edges of an axis-aligned box."""
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.stack([c[[a, b]] for a, b in edges])
