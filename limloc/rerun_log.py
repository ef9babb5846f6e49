"""Record every stage for the rerun viewer: one ``.rrd`` file per run, or a stream on loopback.

Nothing here imports rerun at module level: ``import limloc.rerun_log`` is free, and rerun is
loaded by :meth:`RerunLogger.open` only, so runs without ``--rerun`` never pay for it.

Entity tree (rerun's structure-from-motion layout; children of a camera live in its frame)::

    world                                 AnnotationContext (keypoint fates), static
    world/cloud                           Points3D, display-down-sampled, colours, static
    world/refs/<name>                     Transform3D cam_from_world (ChildFromParent), static
    world/refs/<name>/image               Pinhole (+ EncodedImage JPEG at image=i)
    world/refs/<name>/image/virtual_image DepthImage (uint16 millimetres)
    world/refs/<name>/image/keypoints     Points2D, class id = fate id (limloc.fates, label = its key)
    world/refs/<name>/visible             Points3D in the camera frame (capped)
    world/lifts/<name>                    LineStrips3D camera centre -> lifted point (capped)
    world/queries/<name>/estimate[/image] Transform3D + Pinhole (+ image, inlier Points2D)
    world/queries/<name>/gt[/image]       Transform3D + Pinhole (+ image when no estimate)
    world/queries/<name>/inliers          Points3D, world frame
    world/refs/<name>/image/residuals     Arrows2D, limloc qa: keypoint -> neighbours' lifted points
    metrics/image/{lift_ratio,visible_points,seconds,depth_edge_risk}   Scalars on timeline ``image``
    metrics/image/{consistency_px,consistency_m}        Scalars on timeline ``image`` (limloc qa)
    metrics/query/{error_t,error_r,inliers}             Scalars on timeline ``query``

Names are escaped with ``rerun.escape_entity_path_part`` (a ``/`` in an image name does not nest).
Rerun puts pixel centres at +0.5 (COLMAP's convention), so 2D points and the Pinhole's principal
point get ``COLMAP_PIXEL_OFFSET`` here. The Pinhole carries no distortion: for OPENCV-type
cameras the 3D frustum is approximate, the 2D overlays are exact.

The file is written to a temporary sibling and renamed by :meth:`RerunLogger.close`;
:meth:`RerunLogger.abort` (or leaving a ``with`` block by an exception) removes it.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import check_output
from .camera import COLMAP_PIXEL_OFFSET, Camera, Pose, pose_error
from .errors import LimlocError
from .fates import FATES

REF_COLOR, EST_COLOR, GT_COLOR = (90, 140, 255), (255, 140, 0), (40, 200, 80)


@dataclass(frozen=True)
class RerunConfig:
    """What is logged and how much (the caps keep the build overhead and the file small).

    max_cloud_points: display down-sample of world/cloud (seeded random subset).
    max_visible_points: per reference image, of the visible set.
    max_lift_lines: per reference image, lift lines (evenly spaced over the lifted keypoints).
    max_inlier_points: per query, inlier correspondences.
    jpeg_quality: for images given as arrays or stored in another format (JPEG files go as-is).
    depth: log the virtual image as a uint16 millimetre depth image.
    frustum_size: image plane distance of the drawn frusta in metres; None: 3 % of the cloud's
        diagonal (0.3 m before log_cloud).
    port: gRPC port of the loopback server (serve mode).
    """

    max_cloud_points: int = 1_000_000
    max_visible_points: int = 20_000
    max_lift_lines: int = 200
    max_inlier_points: int = 5_000
    jpeg_quality: int = 80
    depth: bool = True
    frustum_size: float | None = None
    port: int = 9876
    seed: int = 0

    def __post_init__(self):
        for name in ("max_cloud_points", "max_visible_points", "max_lift_lines", "max_inlier_points"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise LimlocError(f"rerun {name} must be an integer >= 0, got {v}")
        if not 1 <= self.jpeg_quality <= 100:
            raise LimlocError(f"rerun jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if self.frustum_size is not None and not (np.isfinite(self.frustum_size) and self.frustum_size > 0):
            raise LimlocError(f"rerun frustum_size must be > 0, got {self.frustum_size}")
        if not 1 <= int(self.port) <= 65535:
            raise LimlocError(f"rerun port must be in [1, 65535], got {self.port}")


def check_output_path(path: str | os.PathLike, overwrite: bool = True) -> tuple[Path, Path]:
    """Validate an ``.rrd`` output path before any work starts.

    overwrite: an existing file is replaced (on close, atomically); False refuses it.

    Returns:
        (path, temporary sibling) — the sibling has been created empty (a real write test).
    Raises:
        LimlocError naming the path when it cannot be written.
    """
    path = Path(path)
    if path.suffix != ".rrd":
        raise LimlocError(f"{path}: rerun recording must end in .rrd")
    if path.is_dir():
        raise LimlocError(f"{path}: rerun recording path is a directory")
    check_output(path, overwrite)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise LimlocError(f"{path}: directory {parent} does not exist")
    tmp = parent / f".{path.name}.{os.getpid()}.partial"
    try:
        with open(tmp, "wb"):
            pass
    except OSError as e:
        raise LimlocError(f"{path}: cannot write to {parent} ({e.strerror or e})") from e
    if not os.access(parent, os.W_OK):  # the probe passes as root; keep the two in step
        tmp.unlink(missing_ok=True)
        raise LimlocError(f"{path}: cannot write to {parent} (permission denied)")
    return path, tmp


def _subsample(n: int, cap: int, rng: np.random.Generator) -> np.ndarray | None:
    """Sorted indices of a random subset of size cap, or None when n <= cap (keep all)."""
    if n <= cap:
        return None
    return np.sort(rng.choice(n, cap, replace=False))


def _even(n: int, cap: int) -> np.ndarray:
    """(min(n, cap),) int64 evenly spaced indices into range(n)."""
    if n <= cap:
        return np.arange(n)
    return np.linspace(0, n - 1, cap).round().astype(np.int64)


def _residual_colors(residual_px: np.ndarray, full_px: float = 10.0) -> np.ndarray:
    """(K, 3) uint8: yellow for agreeing points, red at ``full_px`` and beyond."""
    t = np.clip(np.nan_to_num(np.asarray(residual_px, np.float64), nan=full_px, posinf=full_px) / full_px, 0, 1)
    return np.stack([np.full_like(t, 255), 255 * (1 - t), np.zeros_like(t)], axis=1).astype(np.uint8)


def _rerun_intrinsics(camera: Camera) -> np.ndarray:
    """(3, 3) K in rerun's pixel convention (centres at +0.5, like COLMAP)."""
    K = camera.K()
    K[0, 2] += COLMAP_PIXEL_OFFSET
    K[1, 2] += COLMAP_PIXEL_OFFSET
    return K


class RerunLogger:
    """A rerun sink for map builds, localization and evaluation (see the module docstring).

    Use :meth:`open`; call :meth:`close` when done (or use it as a context manager).
    """

    def __init__(self, rec, path: Path | None, tmp: Path | None, config: RerunConfig, serve_uri: str | None):
        import rerun as rr

        self._rr = rr
        self.rec = rec
        self.path = path
        self._tmp = tmp
        self.config = config
        self.serve_uri = serve_uri
        self._rng = np.random.default_rng(config.seed)
        self._xyz: np.ndarray | None = None
        self._frustum = config.frustum_size or 0.3
        self._refs: dict[str, float] = {}  # entity-escaped name -> lift ratio
        self._queries: dict[str, tuple[float, str]] = {}  # escaped name -> (error_t, image entity)
        self._closed = False
        self.rec.log("world", rr.AnnotationContext(
            [rr.ClassDescription(info=rr.AnnotationInfo(id=k, label=lab, color=col))
             for k, lab, col in ((f.id, f.key, f.color) for f in FATES)]), static=True)

    # ------------------------------------------------------------------ lifecycle

    @classmethod
    def open(cls, path: str | os.PathLike | None = None, serve: bool = False, app_id: str = "limloc",
             config: RerunConfig = RerunConfig(), overwrite: bool = True) -> "RerunLogger":
        """Validate the output, then start the recording.

        Args:
            path: ``.rrd`` file to write (atomically, on close); None: no file.
            serve: also stream to viewers over gRPC on 127.0.0.1:config.port (the server stops
                on close; viewers that connected keep what they received).
            overwrite: replace an existing file (False: LimlocError).
        Raises:
            LimlocError for an unwritable path, neither path nor serve, or rerun missing.
        """
        if path is None and not serve:
            raise LimlocError("rerun logging needs an .rrd path or serve mode")
        out = tmp = None
        if path is not None:
            out, tmp = check_output_path(path, overwrite)
        try:
            import rerun as rr
        except ImportError as e:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise LimlocError("rerun logging needs the rerun-sdk package") from e
        rec = rr.RecordingStream(app_id)
        sinks, uri = [], None
        try:
            if tmp is not None:
                sinks.append(rr.FileSink(str(tmp)))
            if serve:
                server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(config.port))
                uri = server.uri
                sinks.append(server)
            rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        except Exception as e:  # a port in use, a sink that failed to open
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise LimlocError(f"rerun: could not start the recording ({e})") from e
        return cls(rec, out, tmp, config, uri)

    def close(self) -> Path | None:
        """Send the final blueprint, flush, and move the file into place. Returns its path."""
        if self._closed:
            return self.path
        self._closed = True
        self.rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is None:
            return None
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Stop the recording and remove the partial file."""
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.disconnect()
        finally:
            if self._tmp is not None:
                self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    # ------------------------------------------------------------------ stages

    def _at(self, timeline: str, index: int) -> None:
        # Time is sticky per thread: clear the other timeline so query rows carry no image index.
        self.rec.reset_time()
        self.rec.set_time(timeline, sequence=int(index))

    def log_cloud(self, xyz, rgb: np.ndarray | None = None) -> None:
        """The LiDAR cloud, static. Keeps ``xyz`` (no copy) for the lift lines of later images.

        Args:
            xyz: (P, 3) world points, or a limloc.tiled.TiledCloud: its per-tile sample
                (``TiledCloud.overview``) is logged and its rows are read by tile later.
            rgb: (P, 3) uint8 or None (a tiled cloud's own colours are used).
        """
        from .tiled import TiledCloud

        rr = self._rr
        if isinstance(xyz, TiledCloud):
            self._xyz = xyz
            lo, hi = xyz.bounds()
            _, pts, cols = xyz.overview(self.config.max_cloud_points)
        else:
            xyz = np.asarray(xyz)
            self._xyz = xyz
            lo, hi = (xyz.min(axis=0), xyz.max(axis=0)) if len(xyz) else (None, None)
            keep = _subsample(len(xyz), self.config.max_cloud_points, self._rng)
            pts = xyz if keep is None else xyz[keep]
            cols = None if rgb is None else (rgb if keep is None else rgb[keep])
        if self.config.frustum_size is None and lo is not None:
            self._frustum = max(0.03 * float(np.linalg.norm(hi - lo)), 1e-3)
        self.rec.log("world/cloud", rr.Points3D(pts.astype(np.float32), colors=cols), static=True)

    def log_dataset_cloud(self, dataset, access: str = "auto") -> None:
        """:meth:`log_cloud` of a dataset's cloud, read as a build with this cloud ``access`` reads it
        (limloc.tiled.read_by_tiles): a tile store by tiles is never loaded whole."""
        from .tiled import TiledCloud, read_by_tiles

        if read_by_tiles(dataset.cloud_path, access):
            self.log_cloud(TiledCloud(dataset.cloud_path))
        else:
            self.log_cloud(dataset.cloud.xyz, dataset.cloud.rgb)

    def log_reference(
        self, index: int, view, result, visible_xyz: np.ndarray | None = None,
        virtual_depth: np.ndarray | None = None, image: np.ndarray | None = None, xyz: np.ndarray | None = None,
    ) -> None:
        """One reference image of a map build, at ``image = index``.

        Args:
            view: its limloc.dataset.View (name, camera, cam_from_world pose, image path).
            result: its limloc.stages.ImageResult (keypoints, point_idx, fates, counts, seconds).
            visible_xyz: (K, 3) world points kept by visibility (capped at max_visible_points).
            virtual_depth: (H, W) float32 metres, 0 empty (the virtual image's depth).
            image: (H, W, 3) uint8 RGB; None reads view.image_path (JPEG files are not re-encoded).
            xyz: (P, 3) the full cloud for the lift lines; default the one given to log_cloud.
        """
        rr, cfg = self._rr, self.config
        cam, pose = view.camera, view.pose
        name = rr.escape_entity_path_part(result.name)
        ent = self._log_camera(result.name, cam, pose)
        self._refs[name] = result.lift_ratio
        self._at("image", index)
        self._log_image(ent + "/image", view, image)
        if virtual_depth is not None and cfg.depth:
            self._log_depth(ent + "/image/virtual_image", virtual_depth)
        kp = np.asarray(result.features.keypoints, np.float32)
        if result.fates is None:
            raise LimlocError(f"rerun: {result.name}: the result carries no keypoint fates")
        fates = np.asarray(result.fates, np.uint16)
        self.rec.log(ent + "/image/keypoints",
                     rr.Points2D(kp + np.float32(COLMAP_PIXEL_OFFSET), class_ids=fates, radii=-2.0))
        if visible_xyz is not None:
            keep = _subsample(len(visible_xyz), cfg.max_visible_points, self._rng)
            vis = visible_xyz if keep is None else np.asarray(visible_xyz)[keep]
            # Children of the camera entity are in its frame.
            self.rec.log(ent + "/visible", rr.Points3D(pose.transform(vis).astype(np.float32),
                                                       colors=REF_COLOR, radii=-1.5))
        cloud = self._xyz if xyz is None else xyz
        if cloud is not None and cfg.max_lift_lines:
            lifted = np.flatnonzero(result.point_idx >= 0)
            pick = _even(len(lifted), cfg.max_lift_lines)
            sel = lifted[pick]
            ends = result.points(cloud)[pick]  # the map's points (refined where the build refined them)
            strips = np.stack([np.broadcast_to(pose.center, ends.shape), ends], axis=1).astype(np.float32)
            self.rec.log(f"world/lifts/{name}", rr.LineStrips3D(strips, class_ids=fates[sel], radii=-0.5))
        self.rec.log("metrics/image/lift_ratio", rr.Scalars(result.lift_ratio))
        self.rec.log("metrics/image/visible_points", rr.Scalars(result.visible_points))
        self.rec.log("metrics/image/seconds", rr.Scalars(result.seconds))
        if result.edge_risk is not None and result.lifted:
            self.rec.log("metrics/image/depth_edge_risk", rr.Scalars(result.edge_risk_count / result.lifted))

    def _log_camera(self, name: str, cam: Camera, pose: Pose) -> str:
        """A reference's pose and intrinsics, static (every frustum shows at any time cursor). Returns its entity."""
        rr = self._rr
        ent = f"world/refs/{rr.escape_entity_path_part(name)}"
        self.rec.log(ent, rr.Transform3D(translation=pose.t, mat3x3=pose.R,
                                         relation=rr.TransformRelation.ChildFromParent), static=True)
        self.rec.log(ent + "/image", rr.Pinhole(
            image_from_camera=_rerun_intrinsics(cam), resolution=[cam.width, cam.height],
            camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=self._frustum, color=REF_COLOR),
            static=True)
        return ent

    def log_qa_image(self, index: int, view, scores: dict, arrows: tuple[np.ndarray, np.ndarray, np.ndarray]
                     ) -> None:
        """One reference's map QA (limloc.qa) at ``image = index``: its photo, residual arrows and scores.

        Args:
            view: its limloc.dataset.View (at the map's pose).
            scores: its qa.json entry (consistency_px, consistency_m, ...).
            arrows: limloc.qa.residual_arrows: (K, 2) keypoints, (K, 2) to the neighbours' points'
                projections, (K,) residual px.
        """
        rr = self._rr
        ent = self._log_camera(view.name, view.camera, view.pose)
        score = scores.get("consistency_px")
        self._refs[rr.escape_entity_path_part(view.name)] = -(score or 0.0)  # the blueprint focuses the worst
        self._at("image", index)
        self._log_image(ent + "/image", view, None)
        start, vec, res = arrows
        if len(start):
            self.rec.log(ent + "/image/residuals", rr.Arrows2D(
                origins=np.asarray(start, np.float32) + np.float32(COLMAP_PIXEL_OFFSET),
                vectors=np.asarray(vec, np.float32), colors=_residual_colors(res)))
        for key in ("consistency_px", "consistency_m"):
            if scores.get(key) is not None:
                self.rec.log(f"metrics/image/{key}", rr.Scalars(float(scores[key])))

    def on_build_result(self, index: int, view, result, stages) -> None:
        """build_map's per-image hook: log_reference from the stage outputs.

        Args:
            result: limloc.stages.ImageResult. stages: its limloc.stages.ReferenceStages (None for
                an image reused from a checkpoint). The cloud is the one given to log_cloud.
        """
        if self._xyz is None:
            raise LimlocError("rerun: log_cloud must come before on_build_result")
        from .stages import cloud_points

        if stages is None:
            # Images reused from a checkpoint come without their stage outputs.
            self.log_reference(index, view, result)
            return
        vis_idx = stages.visibility.visible_idx
        # Subsample the indices before gathering: only the kept rows are copied.
        keep = _subsample(len(vis_idx), self.config.max_visible_points, self._rng)
        vis_idx = vis_idx if keep is None else vis_idx[keep]
        self.log_reference(index, view, result, cloud_points(self._xyz, vis_idx), stages.vimg.depth)

    def log_query_result(self, index: int, view, result) -> None:
        """localize's per-query hook, from a limloc.localize.QueryResult (its inlier arrays,
        ``inlier_points2d`` (K,2) / ``inlier_points3d`` (K,3), are used when it has them)."""
        self.log_query(index, view, result.pose, view.pose,
                       getattr(result, "inlier_points2d", None), getattr(result, "inlier_points3d", None),
                       inliers=result.inliers)

    def log_query(
        self, index: int, view, estimate: Pose | None = None, gt: Pose | None = None,
        points2d: np.ndarray | None = None, points3d: np.ndarray | None = None,
        error_t: float | None = None, error_r: float | None = None, inliers: int | None = None,
        image: np.ndarray | None = None,
    ) -> None:
        """One query of a localization run, at ``query = index``.

        Args:
            view: its limloc.dataset.View (camera; its pose is used as gt when gt is None).
            estimate, gt: cam_from_world, or None (not localized / no ground truth).
            points2d: (K, 2) inlier keypoints (centres at integers); points3d: (K, 3) their world
                points (capped at max_inlier_points).
            error_t (m), error_r (deg): computed from estimate and gt when not given.
            inliers: the inlier count (default len(points2d), 0 without).
            image: (H, W, 3) uint8 RGB; None reads view.image_path.
        """
        rr, cfg = self._rr, self.config
        cam = view.camera
        gt = gt if gt is not None else view.pose
        name = rr.escape_entity_path_part(view.name)
        ent = f"world/queries/{name}"
        if estimate is not None and gt is not None and (error_t is None or error_r is None):
            et, er = pose_error(estimate, gt)
            error_t = et if error_t is None else error_t
            error_r = er if error_r is None else error_r
        if inliers is None:
            inliers = 0 if points2d is None else len(points2d)
        self._at("query", index)
        K = _rerun_intrinsics(cam)
        with_image = None
        for sub, pose, color in (("estimate", estimate, EST_COLOR), ("gt", gt, GT_COLOR)):
            if pose is None:
                continue
            self.rec.log(f"{ent}/{sub}", rr.Transform3D(translation=pose.t, mat3x3=pose.R,
                                                        relation=rr.TransformRelation.ChildFromParent))
            self.rec.log(f"{ent}/{sub}/image", rr.Pinhole(
                image_from_camera=K, resolution=[cam.width, cam.height], camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=self._frustum, color=color))
            with_image = with_image or f"{ent}/{sub}/image"
        if with_image is not None:
            self._log_image(with_image, view, image)
            err = float("inf") if estimate is None else (error_t if error_t is not None else 0.0)
            self._queries[name] = (err, with_image)
        if points2d is not None and len(points2d):
            keep = _even(len(points2d), cfg.max_inlier_points)
            if with_image is not None:
                p2 = np.asarray(points2d, np.float32)[keep] + np.float32(COLMAP_PIXEL_OFFSET)
                self.rec.log(f"{with_image}/inliers", rr.Points2D(p2, colors=EST_COLOR, radii=-2.0))
            if points3d is not None:
                self.rec.log(f"{ent}/inliers", rr.Points3D(np.asarray(points3d, np.float32)[keep],
                                                           colors=EST_COLOR, radii=-2.0))
        if error_t is not None:
            self.rec.log("metrics/query/error_t", rr.Scalars(float(error_t)))
        if error_r is not None:
            self.rec.log("metrics/query/error_r", rr.Scalars(float(error_r)))
        self.rec.log("metrics/query/inliers", rr.Scalars(int(inliers)))

    # ------------------------------------------------------------------ encoding

    def _log_image(self, entity: str, view, image: np.ndarray | None) -> None:
        rr = self._rr
        path = Path(view.image_path)
        if image is None and path.suffix.lower() in (".jpg", ".jpeg") and path.is_file():
            # Already compressed: pass the bytes through (no decode, no re-encode).
            self.rec.log(entity, rr.EncodedImage(contents=path.read_bytes(), media_type="image/jpeg"))
            return
        import cv2

        rgb = view.load_image() if image is None else np.asarray(image)
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(self.config.jpeg_quality)])
        if not ok:
            raise LimlocError(f"{path}: could not JPEG-encode the image for rerun")
        self.rec.log(entity, rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))

    def _log_depth(self, entity: str, depth: np.ndarray) -> None:
        # Raw uint16 millimetres: rerun's chunk compression gets within 20 % of PNG at a
        # quarter of the time (7-Scenes: ~390 KB and ~8 ms per 640x480 image).
        mm = np.clip(np.nan_to_num(np.asarray(depth, np.float32), nan=0.0) * 1000.0 + 0.5, 0, 65535)
        self.rec.log(entity, self._rr.DepthImage(mm.astype(np.uint16), meter=1000.0))

    # ------------------------------------------------------------------ layout

    def blueprint(self):
        """The layout sent on close: default_blueprint focused on the worst reference and query."""
        ref = min(self._refs, key=self._refs.get) if self._refs else None
        qry = max(self._queries.values())[1] if self._queries else None
        return default_blueprint(ref, qry, list(self._refs))


@contextmanager
def recording(path: str | None, serve: bool = False, overwrite: bool = True):
    """A command's optional recording: None when neither a path nor serve is asked.

    Opened before the command does any work (a bad path fails at once and leaves nothing),
    aborted if the work fails, closed and announced when it succeeds.
    """
    if not path and not serve:
        yield None
        return
    log = RerunLogger.open(path, serve=serve, overwrite=overwrite)
    if log.serve_uri:
        print(f"rerun: serving on {log.serve_uri}", file=sys.stderr)
    try:
        yield log
    except BaseException:
        log.abort()
        raise
    written = log.close()
    if written is not None:
        print(f"rerun recording written to {written}")


def default_blueprint(focus_ref: str | None = None, focus_query: str | None = None,
                      refs: list[str] | None = None):
    """3D view, the focused image with its overlays, and the scalar plots.

    Args:
        focus_ref: escaped reference name shown in a 2D view (RerunLogger.close: the lowest lift ratio).
        focus_query: image entity of a query shown in a 2D view (close: the largest error).
        refs: escaped reference names whose virtual depth images stay out of the 3D view (they
            would draw one dense point cloud per reference).
    """
    import rerun.blueprint as rrb

    contents = ["+ world/**"] + [f"- world/refs/{n}/image/virtual_image" for n in refs or ()]
    images = []
    if focus_ref is not None:
        images.append(rrb.Spatial2DView(origin=f"world/refs/{focus_ref}/image", name="reference (lowest lift ratio)"))
    if focus_query is not None:
        images.append(rrb.Spatial2DView(origin=focus_query, name="query (largest error)"))
    plots = [rrb.TimeSeriesView(origin="metrics/image", name="per reference"),
             rrb.TimeSeriesView(origin="metrics/query", name="per query")]
    right = [rrb.Tabs(*images)] if images else []
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", contents=contents, name="3D"),
            rrb.Vertical(*right, rrb.Tabs(*plots)),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )
