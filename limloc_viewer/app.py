"""The viser app: GUI handles built in one place, small callbacks, one reconcile step.

Every control's callback only asks for a reconcile (:meth:`ViewerApp.request_sync`). The reconcile
reads all controls, lets :class:`~limloc_viewer.model.ViewerModel` recompute what changed (it
caches the rest) and redraws only the nodes whose inputs changed, inside ``server.atomic()``.
Requests arriving while one runs are coalesced: a slider dragged quickly costs one recompute
per finished recompute, not one per event. Slow jobs (RIR pair metrics, building or loading the
map, localizing) run on worker threads and ask for a reconcile when they finish.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from limloc.errors import LimlocError
from limloc.reduction import RIRConfig, Selection

from . import draw
from .model import FATES, MODES, Localization, ReferenceView, RIRParams, ViewerModel, ViewParams, camera_scale, fov_aspect

log = logging.getLogger("limloc_viewer")

DEMO_SCENE = Path(__file__).resolve().parents[1] / "assets" / "demo_scene"
THUMBNAIL_LIMIT = 400  # more references than this: frustums without thumbnails (start-up time, memory)


@dataclass
class Gui:
    """Every GUI handle, built by :func:`build_gui`."""

    status: viser.GuiMarkdownHandle
    scene_info: viser.GuiMarkdownHandle
    show_cloud: viser.GuiCheckboxHandle
    show_hidden: viser.GuiCheckboxHandle
    show_shell: viser.GuiCheckboxHandle
    reference: viser.GuiDropdownHandle
    counters: viser.GuiMarkdownHandle
    panel: viser.GuiImageHandle
    legend: viser.GuiMarkdownHandle
    blend: viser.GuiSliderHandle
    mode: viser.GuiDropdownHandle
    hpr_exponent: viser.GuiSliderHandle
    s_min: viser.GuiSliderHandle
    s_max: viser.GuiSliderHandle
    max_px: viser.GuiSliderHandle
    keypoint: viser.GuiNumberHandle
    pixel: viser.GuiTextHandle
    nearest: viser.GuiButtonHandle
    keypoint_info: viser.GuiMarkdownHandle
    cell_size: viser.GuiSliderHandle
    cos_threshold: viser.GuiSliderHandle
    min_inliers: viser.GuiSliderHandle
    min_overlap: viser.GuiSliderHandle
    rir_info: viser.GuiMarkdownHandle
    query: viser.GuiDropdownHandle
    localize: viser.GuiButtonHandle
    localize_info: viser.GuiMarkdownHandle


def build_gui(server: viser.ViserServer, model: ViewerModel) -> Gui:
    g = server.gui
    refs = list(model.refs)
    queries = list(model.queries) or ["(no queries)"]
    blank = np.zeros((48, 64, 3), np.uint8)
    status = g.add_markdown("")
    with g.add_folder("Scene", expand_by_default=False):
        scene_info = g.add_markdown("")
        show_cloud = g.add_checkbox("Show cloud", True)
        show_hidden = g.add_checkbox("Show hidden", True, hint="frustum points culled as hidden")
        show_shell = g.add_checkbox("Show shell", True, hint="the shell-compressed cloud, drawn around the camera")
    with g.add_folder("Reference"):
        reference = g.add_dropdown("Reference", refs, initial_value=refs[0])
        counters = g.add_markdown("")
        panel = g.add_image(blank, format="jpeg", jpeg_quality=85)
        legend = g.add_markdown(" ".join(
            f"<span style='color:rgb{draw.FATE_COLORS[k]}'>&#9679;</span> {v}" for k, v in FATES.items()))
        blend = g.add_slider("Depth blend", 0.0, 1.0, 0.05, 0.5, hint="virtual image over the reference image")
    with g.add_folder("Visibility"):
        mode = g.add_dropdown("Visibility mode", list(MODES), initial_value="shell-hpr")
        hpr_exponent = g.add_slider("HPR exponent", 0.0, 6.0, 0.05, 3.0, hint="R = s_max * 10^k")
        s_min = g.add_slider("s_min", 0.1, 10.0, 0.1, 1.0, hint="inner shell radius")
        s_max = g.add_slider("s_max", 0.2, 20.0, 0.1, 2.0, hint="outer shell radius")
        max_px = g.add_slider("max_px", 0.0, 5.0, 0.1, 1.5, hint="lift: largest keypoint-to-pixel distance")
    with g.add_folder("Keypoint"):
        keypoint = g.add_number("Keypoint index", -1, min=-1, step=1, hint="-1: none")
        pixel = g.add_text("Pixel u, v", "", hint="e.g. 320, 240")
        nearest = g.add_button("Nearest keypoint")
        keypoint_info = g.add_markdown("")
    with g.add_folder("RIR"):
        cell_size = g.add_slider("Cell size (m)", 0.25, 10.0, 0.25, RIRConfig.cell_size)
        cos_threshold = g.add_slider("Cos threshold", RIRConfig.match_min_cos, 1.0, 0.01, RIRConfig.cos_threshold)
        min_inliers = g.add_slider("Min inliers", 0, 1000, 5, RIRConfig.min_inliers)
        min_overlap = g.add_slider("Min overlap", 0.0, 1.0, 0.01, RIRConfig.min_overlap,
                                   hint="verified matches / keypoints of the smaller image")
        rir_info = g.add_markdown("")
    with g.add_folder("Query"):
        query = g.add_dropdown("Query", queries, initial_value=queries[0])
        localize = g.add_button("Localize", disabled=not model.queries)
        localize_info = g.add_markdown("" if model.queries else "the dataset has no queries")
    return Gui(status, scene_info, show_cloud, show_hidden, show_shell, reference, counters, panel, legend,
               blend, mode, hpr_exponent, s_min, s_max, max_px, keypoint, pixel, nearest, keypoint_info,
               cell_size, cos_threshold, min_inliers, min_overlap, rir_info, query, localize, localize_info)


@dataclass
class Drawn:
    """What the scene and panel show now (the app's one state object)."""

    view: ReferenceView | None = None
    panel_key: tuple | None = None
    layers: tuple | None = None
    keypoint_key: tuple | None = None
    toggles: tuple | None = None
    rir: RIRParams | None = None
    selection: Selection | None = None
    rir_pending: set = field(default_factory=set)
    colors: dict = field(default_factory=dict)
    retrieved: frozenset = frozenset()
    localization: Localization | None = None
    messages: list[str] = field(default_factory=list)
    last_sync_s: float = 0.0


def _fmt_pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def _node(name: str) -> str:
    """A scene-node path component for an image name ('/' would nest nodes)."""
    return name.replace("/", "_")


class ViewerApp:
    """The viewer: a viser server over a :class:`ViewerModel`."""

    def __init__(self, dataset_path=None, map_dir=None, host: str = "127.0.0.1", port: int = 8080,
                 max_points: int = 300_000, cache_dir=None, build_map: bool | None = None,
                 prepare: bool = True, preview_points: int | None = None):
        """prepare: at start, draw thumbnails, prepare the map (build_map: None = for the demo scene
        only) and compute RIR metrics, on a worker thread. False leaves RIR metrics to the caller."""
        dataset_path = Path(dataset_path) if dataset_path is not None else DEMO_SCENE
        extra = {} if preview_points is None else {"preview_points": preview_points}
        self.model = ViewerModel(dataset_path, map_dir, max_points, cache_dir, **extra)
        self.state = Drawn()
        self._full: ReferenceView | None = None  # the latest full-resolution result from the worker
        self._lock = threading.Lock()
        self._pending = threading.Event()
        # Start-up work and RIR metrics share one worker: the map (when built) goes first, so RIR
        # reuses its features instead of extracting them a second time beside it.
        self._prepare_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-prepare")
        self._localize_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-localize")
        self._full_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-full")
        lo, hi = self.model.extent
        self.scale = camera_scale(lo, hi)
        self.point_size = float(np.clip(0.0025 * np.linalg.norm(hi - lo), 0.002, 0.05))
        self.server = viser.ViserServer(host=host, port=port, label="limloc viewer", verbose=False)
        self.gui = build_gui(self.server, self.model)
        self._wire_callbacks()
        self._draw_world()
        self.prepare = prepare
        if prepare:
            self._prepare_jobs.submit(self._draw_thumbnails)
            if build_map if build_map is not None else self._is_demo():
                self._prepare_jobs.submit(self._prepare_map)
        self.sync()

    # ------------------------------------------------------------------ life cycle

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def stop(self) -> None:
        self._prepare_jobs.shutdown(wait=False, cancel_futures=True)
        self._localize_jobs.shutdown(wait=False, cancel_futures=True)
        self._full_jobs.shutdown(wait=False, cancel_futures=True)
        self.server.stop()

    def wait_idle(self, timeout: float | None = None) -> None:
        """Wait for the worker threads' queued jobs (benchmarks, tests)."""
        for ex in (self._prepare_jobs, self._full_jobs, self._localize_jobs):
            ex.submit(lambda: None).result(timeout)

    def _is_demo(self) -> bool:
        return self.model.map_dir is None and self.model.dataset.root.resolve() == DEMO_SCENE.resolve()

    # ------------------------------------------------------------------ callbacks

    def _wire_callbacks(self) -> None:
        g = self.gui
        g.reference.on_update(lambda _: self._reset_keypoint())
        for h in (g.show_cloud, g.show_hidden, g.show_shell, g.reference, g.blend, g.mode, g.hpr_exponent,
                  g.s_min, g.s_max, g.max_px, g.keypoint, g.cell_size, g.cos_threshold, g.min_inliers,
                  g.min_overlap):
            h.on_update(lambda _: self.request_sync())
        g.nearest.on_click(lambda _: self.pick_nearest_keypoint())
        g.localize.on_click(lambda _: self.localize_selected())

    def _reset_keypoint(self) -> None:
        self.gui.keypoint.value = -1

    def request_sync(self) -> None:
        """Reconcile now, or leave it to the reconcile already running (coalesced)."""
        self._pending.set()
        while self._pending.is_set():
            if not self._lock.acquire(blocking=False):
                return
            try:
                while self._pending.is_set():
                    self._pending.clear()
                    self._sync_locked()
            finally:
                self._lock.release()

    def sync(self) -> None:
        """Reconcile, waiting for a running one (for tests and start-up)."""
        with self._lock:
            self._pending.clear()
            self._sync_locked()
        if self._pending.is_set():
            self.request_sync()

    def pick_nearest_keypoint(self) -> None:
        rv = self.state.view
        try:
            parts = [float(x) for x in self.gui.pixel.value.replace(",", " ").split()]
            if len(parts) != 2:
                raise ValueError
        except ValueError:
            self._show_messages([f"pixel {self.gui.pixel.value!r}: type two numbers, 'u, v'"])
            return
        if rv is None:
            return
        try:
            self.gui.keypoint.value = self.model.nearest_keypoint(rv, (parts[0], parts[1]))
        except LimlocError as e:
            self._show_messages([str(e)])

    def localize_selected(self) -> None:
        name = self.gui.query.value
        if name not in self.model.queries:
            return
        self.gui.localize.disabled = True
        wait = "" if self.model.map_ready else " (loading or building the map first)"
        self.gui.localize_info.content = f"localizing **{name}**{wait}…"
        self._localize_jobs.submit(self._localize_job, name)

    # ------------------------------------------------------------------ reconcile

    def _sync_locked(self) -> None:
        t0 = time.perf_counter()
        messages: list[str] = []
        try:
            with self.server.atomic():
                self._sync_reference(messages)
                self._sync_rir(messages)
                self._sync_frustum_colors()
        except Exception as e:  # a bug must not take the server down: show it, log it
            log.exception("viewer update failed")
            messages.append(f"update failed: {e.__class__.__name__}: {e}")
        self.state.last_sync_s = time.perf_counter() - t0
        self._show_messages(messages)

    def _show_messages(self, messages: list[str]) -> None:
        self.state.messages = messages
        for m in messages:
            log.warning("%s", m)
        self.gui.status.content = "\n\n".join(f"**⚠** {m}" for m in messages)

    def view_params(self) -> ViewParams:
        g = self.gui
        return ViewParams(g.reference.value, g.mode.value, float(g.hpr_exponent.value), float(g.s_min.value),
                          float(g.s_max.value), float(g.max_px.value))

    def _sync_reference(self, messages: list[str]) -> None:
        g, st = self.gui, self.state
        params = self.view_params()
        stale = st.view is None or st.view.params != params
        if stale or (st.view.preview and not self._needs_preview(params)):
            try:
                full = self._full
                if full is not None and full.params == params:
                    rv = full  # computed by the worker, with its own timings
                else:
                    rv = self.model.reference_view(params, self.model.needs_preview(params))
            except LimlocError as e:
                messages.append(f"{e} (showing the last valid result)")
                rv = None
            if rv is not None:
                t0 = time.perf_counter()
                self._draw_visibility(rv)
                st.view = rv
                rv.timings["draw"] = time.perf_counter() - t0
                st.panel_key = st.keypoint_key = st.toggles = None
                if rv.preview:
                    self._full_jobs.submit(self._full_resolution_job, params)
        rv = st.view
        if rv is None:
            return
        if rv.params == params and int(rv.visibility.visible.sum()) == 0:
            messages.append(f"{rv.name}: empty visible set ({len(rv.visibility.frustum_idx)} frustum points)")
        toggles = (g.show_cloud.value, g.show_hidden.value, g.show_shell.value)
        if toggles != st.toggles:
            self._cloud.visible = toggles[0]
            for node, on in ((self._hidden, toggles[1]), (self._shell, toggles[2])):
                if node is not None:
                    node.visible = on
            st.toggles = toggles
        kp = int(g.keypoint.value)
        if kp >= len(rv.features):
            messages.append(f"keypoint index {kp} out of range (0..{len(rv.features) - 1})")
            kp = -1
        panel_key = (id(rv), round(float(g.blend.value), 3), kp)
        if panel_key != st.panel_key:
            if st.layers is None or st.layers[0] is not rv:
                img = self.model.image(rv.name)
                st.layers = (rv, draw.panel_layers(img, rv.vimg.depth, rv.features.keypoints, rv.fates))
            g.panel.image = draw.compose_panel(st.layers[1], float(g.blend.value), kp if kp >= 0 else None)
            st.panel_key = panel_key
        if (id(rv), kp) != st.keypoint_key:
            self._draw_keypoint(rv, kp)
            st.keypoint_key = (id(rv), kp)
        g.counters.content = self._counters_md(rv)

    def _counters_md(self, rv: ReferenceView) -> str:
        c = rv.counters
        t = rv.timings
        steps = ", ".join(f"{k} {1000 * t[k]:.0f} ms" for k in ("shell", "hpr", "zbuffer", "virtual image", "lift", "draw") if k in t)
        lines = []
        if rv.preview:
            lines.append(f"- **preview** on {len(rv.frustum.preview_rows):,} of {len(rv.frustum.idx):,} frustum "
                         "points; the full result follows")
        lines += [
            f"- frustum points: **{c['frustum points']}**",
            f"- visible points: **{c['visible points']}**",
            f"- keypoints: **{c['keypoints']}**",
            f"- lifted: **{c['lifted']}**",
            f"- lift ratio: **{_fmt_pct(c['lift ratio'])}**",
        ]
        if rv.frustum.truth is not None:
            lines.append(f"- visibility precision: **{_fmt_pct(c['visibility precision'])}**, "
                         f"recall: **{_fmt_pct(c['visibility recall'])}**")
        lines.append(f"- last recompute: **{1000 * (t['recompute'] + t.get('draw', 0)):.0f} ms** ({steps})")
        return "\n".join(lines)

    def _sync_rir(self, messages: list[str]) -> None:
        g, st = self.gui, self.state
        params = RIRParams(float(g.cell_size.value), float(g.cos_threshold.value), int(g.min_inliers.value),
                           float(g.min_overlap.value))
        if params == st.rir:
            return
        metrics = self.model.cached_metrics(params.cell_size)
        if metrics is None:
            if not self.prepare:
                g.rir_info.content = "RIR metrics not computed"
                return
            if params.cell_size not in st.rir_pending:
                st.rir_pending.add(params.cell_size)
                self._prepare_jobs.submit(self._metrics_job, params.cell_size)
            g.rir_info.content = f"computing pair metrics for cell size {params.cell_size:g} m…"
            return
        try:
            sel = self.model.selection(metrics, params)
        except LimlocError as e:
            messages.append(str(e))
            return
        st.rir, st.selection = params, sel
        kept, n = int(sel.kept.sum()), len(sel.kept)
        g.rir_info.content = (f"- kept: **{kept}**\n- removed: **{n - kept}**\n- images: {n}, cells: "
                              f"{int(metrics.cells.max()) + 1 if n else 0}, pairs matched: {int((metrics.inliers >= 0).sum())}")

    def _sync_frustum_colors(self) -> None:
        removed = set(self.state.selection.removed_names) if self.state.selection is not None else set()
        for name, handle in self._frustums.items():
            c = (draw.SELECTED if self.state.view is not None and name == self.state.view.name
                 else draw.RETRIEVED if name in self.state.retrieved
                 else draw.REMOVED if name in removed else draw.KEPT)
            if self.state.colors.get(name) != c:
                handle.color = c
                self.state.colors[name] = c

    # ------------------------------------------------------------------ drawing

    def _draw_world(self) -> None:
        m, scene = self.model, self.server.scene
        lo, hi = m.extent
        refs = list(m.refs.values())
        up = -np.mean([v.pose.R[1] for v in refs], axis=0)  # image "up" of the references
        scene.set_up_direction(up / np.linalg.norm(up))
        up = up / np.linalg.norm(up)
        # Start inside the capture (a scan is seen from within): above the references' centroid,
        # stepped back along the longest horizontal axis, looking at the cloud's centre.
        centroid = np.mean([v.pose.center for v in refs], axis=0)
        span = (hi - lo) - np.abs(up) * (hi - lo)
        back = np.eye(3)[int(np.argmax(span))] * 0.3 * span.max()
        self.server.initial_camera.position = centroid - back + up * 0.35 * float(np.abs(up) @ (hi - lo))
        self.server.initial_camera.look_at = (lo + hi) / 2 + back * 0.5
        idx = m.display_idx
        colors = m.rgb[idx] if m.rgb is not None else draw.height_colors(m.xyz[idx])
        self._cloud = scene.add_point_cloud("/world/cloud", m.xyz[idx].astype(np.float32), colors,
                                            point_size=self.point_size, precision="float32")
        scene.add_line_segments("/world/extent", draw.bbox_segments(lo, hi), (120, 120, 120), thickness=1.5,
                                thickness_units="screen")
        self.gui.scene_info.content = (
            f"- cloud: **{len(m.xyz):,}** points (showing {len(idx):,})\n"
            f"- extent: {' × '.join(f'{x:.2f}' for x in hi - lo)} m\n"
            f"- references: {len(m.refs)}, queries: {len(m.queries)}\n"
            f"- map: {m.map_dir if m.map_dir else 'built on first Localize' if not self._is_demo() else 'building in the background'}")
        self._frustums: dict[str, viser.CameraFrustumHandle] = {}
        for v in refs:
            self._frustums[v.name] = self._add_frustum(f"/refs/{_node(v.name)}/frustum", v, draw.KEPT)
            self._frustums[v.name].on_click(lambda _e, n=v.name: setattr(self.gui.reference, "value", n))
        for q in m.queries.values():
            if q.pose is not None:
                self._add_frustum(f"/queries/{_node(q.name)}/gt", q, draw.QUERY_GT, 0.8)
        self._visible = self._hidden = self._shell = None
        self._ray = self._point = None
        self._loc_nodes: list = []

    def _add_frustum(self, path: str, view, color, size: float = 1.0, pose=None):
        fov, aspect = fov_aspect(view.camera)
        wxyz, pos = draw.wxyz_position(pose if pose is not None else view.pose)
        return self.server.scene.add_camera_frustum(path, fov, aspect, scale=self.scale * size, color=color,
                                                    wxyz=wxyz, position=pos, thickness=2.0,
                                                    thickness_units="screen")

    def _draw_visibility(self, rv: ReferenceView) -> None:
        """Visible and hidden frustum points in the world, and the shell around the camera."""
        scene, fr = self.server.scene, rv.frustum
        v = self.model.refs[rv.name]
        m = len(fr.idx)
        entry = np.full(m, -1, np.int64)  # frustum row -> visibility entry
        entry[rv.rows] = np.arange(len(rv.rows))
        rows = fr.display_rows[entry[fr.display_rows] >= 0]
        vis = rv.visibility.visible[entry[rows]]
        centre = v.pose.center
        # Positions relative to the camera keep float16 precise.
        pts = (self.model.xyz[fr.idx[rows]] - centre).astype(np.float16)
        size = self.point_size * 1.6
        self._visible = scene.add_point_cloud("/visibility/visible", pts[vis], draw.VISIBLE, point_size=size,
                                              position=centre, precision="float16")
        self._hidden = scene.add_point_cloud("/visibility/hidden", pts[~vis], draw.HIDDEN, point_size=size,
                                             position=centre, precision="float16",
                                             visible=bool(self.gui.show_hidden.value))
        if rv.visibility.shelled is None:
            if self._shell is not None:
                self._shell.remove()
                self._shell = None
            return
        shelled = rv.visibility.shelled[entry[rows]]
        # Only the ratio s_min/s_max matters: draw the outer radius at a size readable in the scene.
        k = 3.0 * self.scale / float(rv.params.s_max)
        colors = np.where(vis[:, None], np.array(draw.VISIBLE, np.uint8), np.array(draw.HIDDEN, np.uint8))
        wxyz, pos = draw.wxyz_position(v.pose)
        self._shell = scene.add_point_cloud("/visibility/shell", (shelled * k).astype(np.float16), colors,
                                            point_size=size * 0.6, wxyz=wxyz, position=pos, precision="float16",
                                            visible=bool(self.gui.show_shell.value))

    def _draw_keypoint(self, rv: ReferenceView, kp: int) -> None:
        g, scene = self.gui, self.server.scene
        for h in (self._ray, self._point):
            if h is not None:
                h.remove()
        self._ray = self._point = None
        if kp < 0:
            g.keypoint_info.content = "pick a keypoint by index, or type a pixel and press *Nearest keypoint*"
            return
        info = self.model.keypoint_info(rv, kp)
        v = self.model.refs[rv.name]
        c = v.pose.center
        if info.point_world is not None:
            end = info.point_world
        else:
            far = float(np.percentile(rv.frustum.points_cam[:, 2], 95)) if len(rv.frustum.idx) else 3 * self.scale
            end = draw.image_plane_points(v.camera, v.pose, np.array([info.uv]), far)[0]
        self._ray = scene.add_line_segments("/lift/ray", np.array([[c, end]]), draw.RAY, thickness=3.0,
                                            thickness_units="screen")
        if info.point_world is not None:
            self._point = scene.add_icosphere("/lift/point", radius=self.point_size * 2.5, color=draw.RAY,
                                              position=info.point_world)
        lines = [f"keypoint **{kp}** at ({info.uv[0]:.1f}, {info.uv[1]:.1f}): **{FATES[info.fate]}** ({info.reason})"]
        if info.point_idx >= 0:
            lines.append(f"- point #{info.point_idx}, depth **{info.depth:.3f} m**")
        if info.gt_depth is not None:
            err = info.depth_error
            lines.append(f"- ground-truth depth {info.gt_depth:.3f} m" +
                         (f", error **{100 * err:+.1f} cm**" if err is not None else ""))
        g.keypoint_info.content = "\n".join(lines)

    def _draw_localization(self, loc: Localization) -> None:
        scene, st = self.server.scene, self.state
        for h in self._loc_nodes:
            h.remove()
        self._loc_nodes = []
        v = self.model.queries[loc.name]
        base = f"/queries/{_node(loc.name)}"
        if loc.pose is not None:
            self._loc_nodes.append(self._add_frustum(f"{base}/estimate", v, draw.QUERY_EST, 0.8, pose=loc.pose))
        anchor = loc.pose if loc.pose is not None else v.pose
        if anchor is not None and loc.inliers.any():
            kp = loc.keypoints[loc.inliers]
            start = draw.image_plane_points(v.camera, anchor, kp, self.scale * 0.8)
            seg = np.stack([start, loc.points[loc.inliers]], axis=1)
            self._loc_nodes.append(scene.add_line_segments(f"{base}/inliers", seg, draw.INLIER, thickness=1.0,
                                                           thickness_units="screen"))
        st.localization = loc
        st.retrieved = frozenset(n for n, _ in loc.retrieved)
        n_in = int(loc.inliers.sum())
        lines = [f"query **{loc.name}**: "]
        if loc.pose is None:
            lines[0] += f"**not localized** — {loc.reason}"
        elif loc.error is not None:
            lines[0] += f"error **{loc.error[0]:.1f} cm / {loc.error[1]:.2f} deg**"
        else:
            lines[0] += "localized (no ground truth to compare)"
        lines.append(f"- inliers {n_in} of {len(loc.inliers)} 2D-3D correspondences")
        lines.append(f"- retrieved: {', '.join(n for n, _ in loc.retrieved[:10])}")
        lines.append(f"- {loc.seconds:.2f} s")
        self.gui.localize_info.content = "\n".join(lines)

    def _needs_preview(self, params: ViewParams) -> bool:
        try:
            return self.model.needs_preview(params)
        except LimlocError:
            return False

    # ------------------------------------------------------------------ slow jobs (worker threads)

    def _full_resolution_job(self, params: ViewParams) -> None:
        """The exact result after a preview, unless the controls have moved on."""
        if self.view_params() != params:
            return
        try:
            self._full = self.model.reference_view(params)
        except Exception:
            log.exception("full-resolution visibility failed")
            return
        self.request_sync()

    def _metrics_job(self, cell_size: float) -> None:
        def progress(msg: str) -> None:
            self.gui.rir_info.content = f"computing pair metrics for cell size {cell_size:g} m: {msg}"

        try:
            self.model.pair_metrics(cell_size, progress)
        except Exception as e:
            log.exception("RIR pair metrics failed")
            self.gui.rir_info.content = f"**⚠** RIR failed: {e}"
            return
        finally:
            self.state.rir_pending.discard(cell_size)
        self.state.rir = None  # re-select with the new metrics
        self.request_sync()

    def _draw_thumbnails(self) -> None:
        if len(self._frustums) > THUMBNAIL_LIMIT:
            return
        try:
            for name, h in self._frustums.items():
                h.image = draw.thumbnail(self.model.refs[name].load_image())
        except Exception:
            log.exception("thumbnails failed")

    def _prepare_map(self) -> None:
        try:
            self.model.localizer(progress=lambda msg: setattr(self.gui.localize_info, "content", f"map: {msg}…"))
            self.gui.localize_info.content = f"map ready: `{self.model.map_dir}`"
        except Exception as e:
            log.exception("map preparation failed")
            self.gui.localize_info.content = f"**⚠** map failed: {e}"

    def _localize_job(self, name: str) -> None:
        try:
            if not self.model.map_ready:
                self.model.localizer(progress=lambda msg: setattr(
                    self.gui.localize_info, "content", f"localizing **{name}**: {msg}…"))
            loc = self.model.localize(name)
            with self._lock, self.server.atomic():
                self._draw_localization(loc)
                self._sync_frustum_colors()
        except Exception as e:
            log.exception("localization failed")
            self.gui.localize_info.content = f"**⚠** localization failed: {e}"
        finally:
            self.gui.localize.disabled = False
            self.request_sync()


def serve(dataset_path=None, map_dir=None, host: str = "127.0.0.1", port: int = 8080, block: bool = True,
          max_points: int = 300_000, cache_dir=None, build_map: bool | None = None, **kwargs) -> ViewerApp:
    """Start the viewer on a dataset (default: the embedded demo scene).

    With block=True, serve until interrupted (Ctrl-C), then stop; otherwise return the running app.
    """
    app = ViewerApp(dataset_path, map_dir, host, port, max_points, cache_dir, build_map, **kwargs)
    log.info("viewer at %s", app.url)
    if not block:
        return app
    stop = threading.Event()
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return app
