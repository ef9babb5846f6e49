"""The viser app: GUI handles built in one place, small callbacks, one reconcile step.

A :class:`Viewer` holds the server and the :class:`~limloc_viewer.model.ViewerModel` (data and
caches, shared); each browser gets a :class:`Session` (its GUI, scene nodes and state) drawn on its
own viser client, or all browsers share one session on the server (:class:`ViewerApp`).
Every control's callback only asks for a reconcile (:meth:`Session.request_sync`). The reconcile
reads all controls, lets the model recompute what changed (it caches the rest) and redraws only the
nodes whose inputs changed, inside ``atomic()``.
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
from limloc.fates import BY_ID, FATES
from limloc.reduction import RIRConfig, Selection
from limloc.stages import BuildConfig

from . import draw
from .model import (COUNTERS, DEFAULT_CLOUD_POINTS, DEFAULT_FRUSTUM_POINTS, DEFAULT_UPLOAD_FOV_DEG, SORT_KEYS, rank_references, reference_table_md, decode_upload, display_indices, upload_camera, MODES, Localization, ReferenceView, RIRParams, ViewerModel, camera_scale,
                    counter_diffs, counter_value, edit_config, fov_aspect)

log = logging.getLogger("limloc_viewer")

DEMO_SCENE = Path(__file__).resolve().parents[1] / "assets" / "demo_scene"
# More references than this: frustums without thumbnails. Each textured frustum costs about 3 ms
# per frame in software WebGL (113 of them double the 7-Scenes map's frame time); a GPU takes hundreds.
DEFAULT_MAX_THUMBNAILS = 40
SHARED_SESSION = -1  # the key of the one session on the server (viser numbers its clients from 0)


@dataclass
class Gui:
    """Every GUI handle, built by :func:`build_gui`."""

    status: viser.GuiMarkdownHandle
    scene_info: viser.GuiMarkdownHandle
    show_cloud: viser.GuiCheckboxHandle
    show_frustums: viser.GuiCheckboxHandle
    show_hidden: viser.GuiCheckboxHandle
    show_shell: viser.GuiCheckboxHandle
    reference: viser.GuiDropdownHandle
    sort_by: viser.GuiDropdownHandle
    table: viser.GuiMarkdownHandle
    qa_info: viser.GuiMarkdownHandle
    qa_colour: viser.GuiCheckboxHandle
    qa_arrows: viser.GuiCheckboxHandle
    qa_worst: tuple  # (name, viser.GuiButtonHandle) of the worst references, worst first
    built_state: viser.GuiMarkdownHandle
    reset: viser.GuiButtonHandle
    view_from: viser.GuiButtonHandle
    counters: viser.GuiMarkdownHandle
    panel: viser.GuiImageHandle
    legend: viser.GuiMarkdownHandle
    layer: viser.GuiDropdownHandle
    show_keypoints: viser.GuiCheckboxHandle
    colour_bar: viser.GuiMarkdownHandle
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
    rir_compute: viser.GuiButtonHandle
    rir_info: viser.GuiMarkdownHandle
    query: viser.GuiDropdownHandle
    localize: viser.GuiButtonHandle
    upload_focal: viser.GuiNumberHandle
    upload_fov: viser.GuiSliderHandle
    upload: viser.GuiUploadButtonHandle
    localize_info: viser.GuiMarkdownHandle


def build_gui(api, model: ViewerModel) -> Gui:
    """Every control, on ``api``'s GUI (a viser client's, or the server's shared one)."""
    g = api.gui
    refs = list(model.refs)
    queries = list(model.queries) or ["(no queries)"]
    blank = np.zeros((48, 64, 3), np.uint8)
    cfg = model.map_config
    vis, lift = cfg.visibility, cfg.lift
    status = g.add_markdown("**loading** the first reference and the cloud…")
    with g.add_folder("Scene", expand_by_default=False):
        scene_info = g.add_markdown("")
        g.add_markdown(draw.scene_legend_md())
        show_cloud = g.add_checkbox("Show cloud", True)
        show_frustums = g.add_checkbox("Show frustums", True, hint="every reference and query; the selected "
                                       "reference's stays")
        show_hidden = g.add_checkbox("Show removed", True, hint="frustum points removed by visibility")
        # Off by default: tens of thousands of points near the 3D camera are costly in software WebGL.
        show_shell = g.add_checkbox("Show shell", False, hint="the shell-compressed cloud, drawn around the camera")
    with g.add_folder("References", expand_by_default=False):
        sort_by = g.add_dropdown("Sort by", list(SORT_KEYS), initial_value="lift ratio",
                                 hint="worst first; the Reference dropdown follows this order")
        table = g.add_markdown("")
    qa = model.qa
    with g.add_folder("Map QA", expand_by_default=qa is not None):
        qa_colour = g.add_checkbox("Colour frustums by QA", qa is not None, disabled=qa is None,
                                   hint="consistency_px of limloc qa: green 0 px ... red at the saturation")
        qa_arrows = g.add_checkbox("Residual arrows", qa is not None, disabled=qa is None,
                                   hint="on the selected reference's inspector image: keypoint -> where its "
                                        "neighbours' matched lifted points project")
        g.add_markdown(draw.qa_legend_md(qa) if qa is not None else
                       "no QA: run `limloc qa MAP DATASET OUT` and pass `--qa OUT`")
        worst = []
        for i, n in enumerate((qa or {}).get("worst", [])[:QA_WORST]):
            px = qa["images"][n]["consistency_px"]
            worst.append((n, g.add_button(f"{i + 1}. {n}: {'-' if px is None else f'{px:.1f} px'}",
                                          hint="select this reference")))
        qa_info = g.add_markdown("")
    with g.add_folder("Reference"):
        reference = g.add_dropdown("Reference", refs, initial_value=refs[0])
        built_state = g.add_markdown("")
        reset = g.add_button("Reset to map", disabled=True, hint="the map's recorded configuration")
        view_from = g.add_button("View from this reference",
                                 hint="put the 3D camera at the reference: its inspector image fills the view; "
                                      "click a pixel there to pick a keypoint")
        counters = g.add_markdown("")
        panel = g.add_image(blank, format="jpeg", jpeg_quality=85)
        legend = g.add_markdown(draw.fate_legend_md())
        layer = g.add_dropdown("Inspector layer", list(draw.LAYERS), initial_value="photo",
                               hint="also drawn on the reference's image plane in 3D")
        show_keypoints = g.add_checkbox("Keypoints", True, hint="keypoints coloured by fate")
        colour_bar = g.add_markdown("")
        blend = g.add_slider("Depth blend", 0.0, 1.0, 0.05, 0.5, hint="virtual image over the reference image")
    with g.add_folder("Visibility"):
        mode = g.add_dropdown("Visibility mode", list(MODES), initial_value=vis.mode)
        hpr_exponent = g.add_slider("HPR exponent", 0.0, 6.0, 0.05, _clip(vis.hpr_exponent, 0.0, 6.0),
                                    hint="R = s_max * 10^k")
        s_min = g.add_slider("s_min", 0.1, 10.0, 0.1, _clip(vis.s_min, 0.1, 10.0), hint="inner shell radius")
        s_max = g.add_slider("s_max", 0.2, 20.0, 0.1, _clip(vis.s_max, 0.2, 20.0), hint="outer shell radius")
        max_px = g.add_slider("max_px", 0.0, 5.0, 0.1, _clip(lift.max_px, 0.0, 5.0),
                              hint="lift: largest keypoint-to-pixel distance")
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
        rir_compute = g.add_button("Compute RIR metrics", hint="match every same-cell pair (slow on big maps)")
        rir_info = g.add_markdown("not computed: press *Compute RIR metrics*")
    with g.add_folder("Query"):
        query = g.add_dropdown("Query", queries, initial_value=queries[0])
        localize = g.add_button("Localize", disabled=not model.queries)
        upload_focal = g.add_number("Photo focal (px)", 0.0, min=0.0, step=1.0,
                                    hint="focal length of the photo in pixels; 0: from the field of view")
        upload_fov = g.add_slider("Photo FOV (deg)", 20.0, 120.0, 1.0, DEFAULT_UPLOAD_FOV_DEG,
                                  hint="horizontal field of view, used when the focal length is 0")
        upload = g.add_upload_button("Localize a photo", mime_type="image/*",
                                     hint="a JPEG or PNG that is not in the dataset")
        localize_info = g.add_markdown("" if model.queries else "the dataset has no queries")
    return Gui(status, scene_info, show_cloud, show_frustums, show_hidden, show_shell, reference, sort_by, table,
               qa_info, qa_colour, qa_arrows, tuple(worst), built_state, reset, view_from,
               counters, panel, legend, layer, show_keypoints, colour_bar, blend, mode, hpr_exponent, s_min, s_max, max_px, keypoint, pixel, nearest,
               keypoint_info, cell_size, cos_threshold, min_inliers, min_overlap, rir_compute, rir_info, query,
               localize, upload_focal, upload_fov, upload, localize_info)


# Worst references listed as buttons in the Map QA folder.
QA_WORST = 10


def _clip(x: float, lo: float, hi: float) -> float:
    return float(min(max(x, lo), hi))


# The GUI controls of a BuildConfig: (handle name, config section, field, slider step).
CONTROLS = (("hpr_exponent", "visibility", "hpr_exponent", 0.05), ("s_min", "visibility", "s_min", 0.1),
            ("s_max", "visibility", "s_max", 0.1), ("max_px", "lift", "max_px", 0.1))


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
    rir_requested: bool = False
    colors: dict = field(default_factory=dict)
    retrieved: frozenset = frozenset()
    localization: Localization | None = None
    messages: list[str] = field(default_factory=list)
    last_sync_s: float = 0.0


# Counters that are shares (shown in per cent).
PERCENT_COUNTERS = ("lift ratio", "visibility precision", "visibility recall", "depth-edge risk")


def _fmt_pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def _fmt(label: str, v) -> str:
    """A counter as the panel writes it."""
    if v is None:
        return "n/a"
    if label in PERCENT_COUNTERS:
        return _fmt_pct(v)
    if label == "lift error median":
        return f"{100 * v:.2f} cm"
    return f"{int(v):,}"


def _delta(label: str, diffs: dict) -> str:
    """' (+38)' / ' (-0.02)' against the map, '' when unchanged."""
    if label not in diffs:
        return ""
    a, b = diffs[label]
    if a is None or b is None:
        return f" (map: {_fmt(label, b)})"
    d = a - b
    if label in PERCENT_COUNTERS:
        return f" ({d:+.2f})"
    if label == "lift error median":
        return f" ({100 * d:+.2f} cm)"
    return f" ({int(d):+,})"


def _node(name: str) -> str:
    """A scene-node path component for an image name ('/' would nest nodes)."""
    return name.replace("/", "_")


class Viewer:
    """The viser server, the :class:`ViewerModel` (data and caches) and its sessions.

    ``per_client=True`` (``limloc view``): every browser that connects gets its own
    :class:`Session`, with its own reference, controls, query and panel; the model's caches are
    shared, so a result one browser computed is a cache hit for the next. ``per_client=False``:
    one session on the server itself, which every browser shares (:class:`ViewerApp`).
    """

    def __init__(self, dataset_path=None, map_dir=None, host: str = "127.0.0.1", port: int = 8080,
                 max_points: int = DEFAULT_CLOUD_POINTS, cache_dir=None, build_map: bool | None = None,
                 prepare: bool = True, preview_points: int | None = None,
                 max_frustum_points: int = DEFAULT_FRUSTUM_POINTS, max_thumbnails: int = DEFAULT_MAX_THUMBNAILS,
                 per_client: bool = True, qa_dir=None, cloud_access: str = "auto"):
        """prepare: at start, draw thumbnails and prepare the map for localization (build_map: None =
        for the demo scene only), on a worker thread. RIR metrics are computed when asked for."""
        dataset_path = Path(dataset_path) if dataset_path is not None else DEMO_SCENE
        extra = {} if preview_points is None else {"preview_points": preview_points}
        if max_thumbnails < 0:
            raise LimlocError(f"--max-thumbnails must be 0 or more, got {max_thumbnails}")
        self.model = ViewerModel(dataset_path, map_dir, max_points, cache_dir, max_frustum_points=max_frustum_points,
                                 qa_dir=qa_dir, cloud_access=cloud_access, **extra)
        self.max_thumbnails = int(max_thumbnails)
        self.prepare = prepare
        lo, hi = self.model.extent
        self.scale = camera_scale(lo, hi)
        self.point_size = float(np.clip(0.0025 * np.linalg.norm(hi - lo), 0.002, 0.05))
        self.sessions: dict[int, Session] = {}
        self._sessions_lock = threading.Lock()
        # The map is prepared once for every session, on its own worker.
        self._map_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-map")
        self.server = viser.ViserServer(host=host, port=port, label="limloc viewer", verbose=False)
        self._set_initial_camera()
        if prepare and (build_map if build_map is not None else self.is_demo()):
            self._map_jobs.submit(self._prepare_map)
        if per_client:
            self.server.on_client_connect(self._connect)
            self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def is_demo(self) -> bool:
        return self.model.map_dir is None and self.model.dataset.root.resolve() == DEMO_SCENE.resolve()

    def stop(self) -> None:
        self._map_jobs.shutdown(wait=False, cancel_futures=True)
        with self._sessions_lock:
            sessions = list(self.sessions.values())
        for s in sessions:
            s.close()
        self.server.stop()

    def wait_idle(self, timeout: float | None = None) -> None:
        """Wait for the queued jobs of the map and of every session (benchmarks, tests)."""
        self._map_jobs.submit(lambda: None).result(timeout)
        with self._sessions_lock:
            sessions = list(self.sessions.values())
        for s in sessions:
            s.wait_jobs(timeout)

    def register(self, session: Session) -> None:
        with self._sessions_lock:
            # A browser that left while its session was being made: nothing will close it later.
            if session.key != SHARED_SESSION and session.key not in self.server.get_clients():
                session.close()
                return
            self.sessions[session.key] = session

    def _connect(self, client) -> None:
        # viser runs this on its thread pool once the browser reported its camera.
        try:
            Session(self, client, client.client_id)
        except Exception:
            log.exception("opening a session failed")
            raise

    def _disconnect(self, client) -> None:
        with self._sessions_lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def _set_initial_camera(self) -> None:
        # Behind and above the first reference, looking where it looks: its frustum, its inspector
        # image and the part of the cloud it sees frame the first view of every browser.
        refs = list(self.model.refs.values())
        up = -np.mean([v.pose.R[1] for v in refs], axis=0)  # image "up" of the references
        up = up / np.linalg.norm(up)
        first = refs[0].pose
        ahead = first.viewing_direction
        self.server.initial_camera.position = first.center - ahead * 4.0 * self.scale + up * 1.5 * self.scale
        self.server.initial_camera.look_at = first.center + ahead * 3.0 * self.scale

    def _each_session(self, fn) -> None:
        with self._sessions_lock:
            sessions = list(self.sessions.values())
        for s in sessions:
            try:
                fn(s)
            except Exception:
                log.exception("session update failed")

    def _prepare_map(self) -> None:
        try:
            self.model.localizer(progress=lambda msg: self._each_session(lambda s: s.map_progress(f"map: {msg}…")))
            self._each_session(lambda s: s.map_prepared(None))
        except Exception as e:
            log.exception("map preparation failed")
            self._each_session(lambda s, error=e: s.map_prepared(error))


class Session:
    """One user's view over the shared model: GUI handles, scene nodes, the state drawn, the
    reconcile and the slow jobs. ``api`` is what it draws on: one viser client (its own GUI and
    scene), or the viser server (one session every browser shares)."""

    def __init__(self, viewer: Viewer, api, key: int):
        self.viewer, self.api, self.model, self.key = viewer, api, viewer.model, key
        self.scale, self.point_size, self.max_thumbnails = viewer.scale, viewer.point_size, viewer.max_thumbnails
        self.state = Drawn()
        self._full: ReferenceView | None = None  # the latest full-resolution result from the worker
        self._exact: ReferenceView | None = None  # the latest exact result drawn
        self._lock = threading.Lock()
        self._pending = threading.Event()
        self._closed = False
        self._prepare_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-prepare")
        self._localize_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-localize")
        self._full_jobs = ThreadPoolExecutor(1, thread_name_prefix="viewer-full")
        self.gui = build_gui(api, self.model)
        self._wire_callbacks()
        self._draw_world()
        if viewer.prepare:
            self._prepare_jobs.submit(self._draw_thumbnails)
        self.sort_references()
        self.sync()
        viewer.register(self)
        if self.model.map_ready:  # prepared before this session was registered to hear of it
            self.map_prepared(None)

    # ------------------------------------------------------------------ life cycle

    def close(self) -> None:
        self._closed = True
        for ex in (self._prepare_jobs, self._localize_jobs, self._full_jobs):
            ex.shutdown(wait=False, cancel_futures=True)

    def wait_jobs(self, timeout: float | None = None) -> None:
        """Wait for this session's queued jobs."""
        for ex in (self._prepare_jobs, self._full_jobs, self._localize_jobs):
            ex.submit(lambda: None).result(timeout)

    def map_progress(self, text: str) -> None:
        self.gui.localize_info.content = text

    def map_prepared(self, error: Exception | None) -> None:
        """The shared map is ready (or failed): say so, and rank the references by it."""
        if error is not None:
            self.gui.localize_info.content = f"**⚠** map failed: {error}"
            return
        self.gui.localize_info.content = f"map ready: `{self.model.map_dir}`"
        self.sort_references()

    # ------------------------------------------------------------------ callbacks

    def _wire_callbacks(self) -> None:
        g = self.gui
        g.reference.on_update(lambda _: self._reset_keypoint())
        for h in (g.show_cloud, g.show_frustums, g.show_hidden, g.show_shell, g.reference, g.blend, g.layer, g.show_keypoints,
                  g.mode, g.hpr_exponent,
                  g.s_min, g.s_max, g.max_px, g.keypoint, g.cell_size, g.cos_threshold, g.min_inliers,
                  g.min_overlap):
            h.on_update(lambda _: self.request_sync())
        g.nearest.on_click(lambda _: self.pick_nearest_keypoint())
        g.localize.on_click(lambda _: self.localize_selected())
        g.reset.on_click(lambda _: self.reset_to_map())
        g.sort_by.on_update(lambda _: self.sort_references())
        g.view_from.on_click(lambda e: self.view_from_reference(e.client))
        g.rir_compute.on_click(lambda _: self.request_rir())
        g.upload.on_upload(lambda _: self.localize_upload())
        for h in (g.qa_colour, g.qa_arrows):
            h.on_update(lambda _: self.request_sync())
        for name, button in g.qa_worst:
            button.on_click(lambda _e, n=name: self.select_reference(n))

    def select_reference(self, name: str) -> None:
        """Show this reference (a worst-image button, a frustum click)."""
        self.gui.reference.value = name

    def _reset_keypoint(self) -> None:
        self.gui.keypoint.value = -1

    def reset_to_map(self) -> None:
        """Every control back to the map's recorded configuration."""
        g, cfg = self.gui, self.model.map_config
        with self.api.atomic():
            g.mode.value = cfg.visibility.mode
            for handle, section, name, _ in CONTROLS:
                getattr(g, handle).value = float(getattr(getattr(cfg, section), name))
        self.request_sync()

    def sort_references(self) -> None:
        """The reference table and the Reference dropdown, worst first by the chosen number."""
        images = self.model.map_images()
        g = self.gui
        if images is None:
            g.table.content = "open a map (`--map`) or localize once (the viewer builds one) to rank references"
            return
        order = rank_references(images, g.sort_by.value)
        order += [n for n in self.model.refs if n not in images]
        g.table.content = reference_table_md(images, order)
        if tuple(g.reference.options) != tuple(order):
            g.reference.options = order

    def request_rir(self) -> None:
        self.state.rir_requested = True
        self.state.rir = None
        self.request_sync()

    def request_sync(self) -> None:
        """Reconcile now, or leave it to the reconcile already running (coalesced)."""
        if self._closed:  # the browser left: nothing to draw on
            return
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

    def localize_upload(self) -> None:
        """Localize the uploaded photo on the open map (a failure is a reason in the panel)."""
        f = self.gui.upload.value
        self.gui.localize_info.content = f"localizing the photo **{f.name}**…"
        self._localize_jobs.submit(self._upload_job, f.name, f.content, float(self.gui.upload_focal.value),
                                   float(self.gui.upload_fov.value))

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
        if self._closed:
            return
        t0 = time.perf_counter()
        messages: list[str] = []
        scene: list = []
        try:
            # GUI first, the 3D scene after, as two message windows: the client applies a window of
            # GUI messages at once, while one that touches the scene waits for a WebGL frame (about
            # half a second each in software WebGL), so the counters do not wait for the redraw.
            with self.api.atomic():
                self._sync_reference(messages, scene)
                self._sync_rir(messages)
            if scene:
                self.api.flush()
                t1 = time.perf_counter()
                with self.api.atomic():
                    for draw_node in scene:
                        draw_node()
                if self.state.view is not None:
                    self.state.view.timings["draw"] = time.perf_counter() - t1
            with self.api.atomic():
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

    def view_config(self) -> BuildConfig:
        """The controls as a BuildConfig: the map's, with what the controls changed replaced.

        A control within half a step of the map's value keeps the map's exact value (sliders snap
        to their step). Raises LimlocError for invalid values (e.g. s_min >= s_max)."""
        g, cfg = self.gui, self.model.map_config
        values = {}
        for handle, section, name, step in CONTROLS:
            v, mapped = float(getattr(g, handle).value), float(getattr(getattr(cfg, section), name))
            values[handle] = mapped if abs(v - mapped) < step / 2 else v
        return edit_config(cfg, g.mode.value, **values)

    def view_key(self) -> tuple[str, BuildConfig]:
        return self.gui.reference.value, self.view_config()

    def _sync_reference(self, messages: list[str], scene: list) -> None:
        """The selected reference's GUI, now; its 3D nodes as calls appended to ``scene``."""
        g, st = self.gui, self.state
        try:
            name, config = self.view_key()
        except LimlocError as e:
            messages.append(f"{e} (showing the last valid result)")
            name = config = None
        stale = config is not None and (st.view is None or (st.view.name, st.view.config) != (name, config))
        if stale or (config is not None and st.view.preview and not self._needs_preview(name, config)):
            try:
                full = self._full
                if full is not None and (full.name, full.config) == (name, config):
                    rv = full  # computed by the worker, with its own timings
                else:
                    preview = self._needs_preview(name, config)
                    if preview:
                        # The exact result starts now, on the worker, beside the preview.
                        self._full_jobs.submit(self._full_resolution_job, name, config)
                    rv = self.model.reference_view(name, config, preview)
            except LimlocError as e:
                messages.append(f"{e} (showing the last valid result)")
                rv = None
            if rv is not None:
                if not rv.preview:
                    scene.append(lambda rv=rv: self._draw_visibility(rv))
                    self._exact = rv
                st.view = rv
                st.panel_key = st.keypoint_key = None
        rv = st.view
        if rv is None:
            return
        if (rv.name, rv.config) == (name, config) and rv.counters["visible_points"] == 0:
            messages.append(f"{rv.name}: empty visible set ({rv.counters['frustum_points']} frustum points)")
        toggles = (g.show_cloud.value, g.show_hidden.value, g.show_shell.value, g.show_frustums.value, rv.name)
        if toggles != st.toggles:
            scene.append(lambda rv=rv: self._sync_toggles(rv, toggles))
            st.toggles = toggles
        kp = int(g.keypoint.value)
        if kp >= len(rv.features):
            messages.append(f"keypoint index {kp} out of range (0..{len(rv.features) - 1})")
            kp = -1
        arrows = self.model.qa_arrows.get(rv.name) if g.qa_arrows.value else None
        panel_key = (id(rv), round(float(g.blend.value), 3), kp, g.layer.value, bool(g.show_keypoints.value),
                     arrows is not None)
        if panel_key != st.panel_key:
            if st.layers is None or st.layers[0] is not rv:
                v = self.model.refs[rv.name]
                gt = self.model.depth(v) if v.depth_path is not None else None
                # A preview's fates come from a sparse image: keep the exact ones drawn until its own follow.
                fates = (self._exact.fates if rv.preview and self._exact is not None and self._exact.name == rv.name
                         else rv.fates)
                st.layers = (rv, draw.panel_layers(self.model.image(rv.name), rv.stages.vimg.depth,
                                                   rv.features.keypoints, fates, gt))
            if g.layer.value not in st.layers[1].layers:
                messages.append(f"{rv.name}: no depth ground truth, so no '{g.layer.value}' layer")
            img = draw.compose_panel(st.layers[1], float(g.blend.value), kp if kp >= 0 else None, g.layer.value,
                                     bool(g.show_keypoints.value))
            if arrows is not None:
                img = draw.residual_overlay(img, st.layers[1].scale, *arrows)
            g.panel.image = img
            if not rv.preview:
                scene.append(lambda rv=rv, img=img: self._draw_inspector(rv, img))
            g.colour_bar.content = draw.colour_bar_md(st.layers[1], g.layer.value)
            st.panel_key = panel_key
        if (id(rv), kp) != st.keypoint_key and not rv.preview:
            scene.append(lambda rv=rv, kp=kp: self._draw_keypoint(rv, kp))
            st.keypoint_key = (id(rv), kp)
        g.counters.content = self._counters_md(rv)
        g.qa_info.content = self._qa_md(rv.name)
        g.built_state.content = self._built_state_md(rv)
        g.reset.disabled = config is None or config == self.model.map_config

    def _counters_md(self, rv: ReferenceView) -> str:
        """The reference's numbers: the map's own when as built, else each with its change against the map."""
        t = rv.timings
        steps = ", ".join(f"{k} {1000 * t[k]:.0f} ms" for k in ("features", "visibility", "render", "lift", "draw")
                          if k in t)
        if rv.preview:
            return self._preview_md(rv)
        shown = rv.baseline if rv.as_built else rv.counters
        diffs = {} if rv.as_built else counter_diffs(rv.counters, rv.baseline)
        lines = []
        for label, path in COUNTERS:
            v = counter_value(shown, path)
            if v is None:
                continue
            lines.append(f"- {label}: **{_fmt(label, v)}**" + _delta(label, diffs))
        fates = shown.get("fates", {})
        for f in FATES:
            if f.key in fates:
                lines.append(f"- <span style='color:rgb{f.color}'>&#9679;</span> fate {f.key}: **{fates[f.key]:,}**"
                             + _delta(f.key, diffs))
        lines.append(f"- last recompute: **{1000 * (t['recompute'] + t.get('draw', 0)):.0f} ms** ({steps})")
        return "\n".join(lines)

    def _qa_md(self, name: str) -> str:
        """The selected reference's entry of qa.json (the numbers limloc qa wrote)."""
        qa = self.model.qa
        if qa is None:
            return ""
        e = qa["images"].get(name)
        if e is None:
            return f"`{name}`: not scored by this QA"
        rank = qa["worst"].index(name) + 1
        arrows = self.model.qa_arrows.get(name)
        def num(key, fmt, k=1.0):
            v = e.get(key)
            return "n/a" if v is None else fmt.format(k * v)

        lines = [f"**{name}**: rank {rank} of {len(qa['worst'])} (worst first)",
                 f"- consistency: {num('consistency_px', '{:.2f} px')} (p90 {num('consistency_px_p90', '{:.2f} px')})",
                 f"- 3D disagreement: {num('consistency_m', '{:.2f} cm', 100.0)}",
                 f"- pairs / matches: {e.get('pairs', 0)} / {e.get('matches', 0)}",
                 f"- depth-edge risk: {_fmt_pct(e.get('depth_edge_risk'))}"]
        if arrows is not None:
            lines.append(f"- residual arrows: {len(arrows[0])} (lengthened x{draw.residual_arrow_scale(arrows[2]):.0f})")
        return "\n".join(lines)

    def _preview_md(self, rv: ReferenceView) -> str:
        """A preview's one trustworthy number: the visible share of its sample, scaled to the frustum.
        Its lift counters come from a sparse virtual image, so they wait for the exact result."""
        c, base = rv.counters, rv.baseline
        frustum = counter_value(base, ("frustum_points",))
        share = c["visible_points"] / max(c["frustum_points"], 1)
        lines = [f"- **preview** on {c['frustum_points']:,} sampled frustum points; the exact numbers follow, "
                 "and the 3D view with them"]
        if frustum is not None:
            est = int(round(share * frustum))
            mapped = counter_value(base, ("visible_points",))
            lines.append(f"- visible points ≈ **{est:,}**" + _delta("visible points", {"visible points": (est, mapped)}))
        lines.append(f"- visible share of the sample: **{_fmt_pct(share)}**")
        lines.append(f"- preview: **{1000 * rv.timings['recompute']:.0f} ms**")
        return "\n".join(lines)

    def _built_state_md(self, rv: ReferenceView) -> str:
        source = f"`{self.model.map_dir}`" if self.model.map_stats is not None else "a default `build-map`"
        if not self.model.in_map_stats(rv.name):
            return (f"**not in the map** — {rv.name} was left out of {source}; the numbers are its "
                    "configuration's" + ("" if rv.as_built else ", edited"))
        if rv.as_built:
            return f"**as built** — the numbers of {source}"
        return f"**edited** — changes against {source} in brackets; *Reset to map* restores it"

    def _sync_rir(self, messages: list[str]) -> None:
        g, st = self.gui, self.state
        params = RIRParams(float(g.cell_size.value), float(g.cos_threshold.value), int(g.min_inliers.value),
                           float(g.min_overlap.value))
        if params == st.rir:
            return
        metrics = self.model.cached_metrics(params.cell_size)
        if metrics is None:
            if not st.rir_requested:
                g.rir_info.content = "not computed: press *Compute RIR metrics*"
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
        qa = self.model.qa["images"] if self.model.qa is not None and self.gui.qa_colour.value else None
        for name, handle in self._frustums.items():
            c = (draw.SELECTED if self.state.view is not None and name == self.state.view.name
                 else draw.RETRIEVED if name in self.state.retrieved
                 else draw.qa_color(qa[name]["consistency_px"]) if qa is not None and name in qa
                 else draw.REMOVED if name in removed else draw.KEPT)
            if self.state.colors.get(name) != c:
                handle.color = c
                self.state.colors[name] = c

    # ------------------------------------------------------------------ drawing

    def _draw_world(self) -> None:
        m, scene = self.model, self.api.scene
        lo, hi = m.extent
        refs = list(m.refs.values())
        up = -np.mean([v.pose.R[1] for v in refs], axis=0)  # image "up" of the references
        scene.set_up_direction(up / np.linalg.norm(up))
        idx = m.display_idx
        colors = m.display_rgb if m.display_rgb is not None else draw.height_colors(m.display_xyz)
        self._cloud = scene.add_point_cloud("/world/cloud", m.display_xyz.astype(np.float32), colors,
                                            point_size=self.point_size, precision="float32")
        scene.add_line_segments("/world/extent", draw.bbox_segments(lo, hi), (120, 120, 120), thickness=1.5,
                                thickness_units="screen")
        self.gui.scene_info.content = (
            f"- cloud: **{len(m.xyz):,}** points (showing {len(idx):,}"
            f"{f', a per-tile sample of {len(m.xyz.store.tiles)} tiles read by frustum' if m.tiled else ''})\n"
            f"- extent: {' × '.join(f'{x:.2f}' for x in hi - lo)} m\n"
            f"- references: {len(m.refs)}, queries: {len(m.queries)}\n"
            f"- frustum thumbnails: {'on' if self.thumbnails else 'off'} "
            f"(`--max-thumbnails` {self.max_thumbnails})\n"
            f"- map: {m.map_dir if m.map_dir else 'built on first Localize' if not self.viewer.is_demo() else 'building in the background'}")
        self._frustums: dict[str, viser.CameraFrustumHandle] = {}
        for v in refs:
            self._frustums[v.name] = self._add_frustum(f"/refs/{_node(v.name)}/frustum", v, draw.KEPT)
            self._frustums[v.name].on_click(lambda _e, n=v.name: self.select_reference(n))
        self._query_frustums = [self._add_frustum(f"/queries/{_node(q.name)}/gt", q, draw.QUERY_GT, 0.8)
                                for q in m.queries.values() if q.pose is not None]
        self._visible = self._hidden = self._shell = None
        self._kp_nodes: list = []
        self._loc_nodes: list = []
        self._inspector = None
        self._inspector_of: str | None = None
        self._drawn_visibility = None
        self._drawn_shell = None

    def _add_frustum(self, path: str, view, color, size: float = 1.0, pose=None, camera=None):
        fov, aspect = fov_aspect(camera if camera is not None else view.camera)
        wxyz, pos = draw.wxyz_position(pose if pose is not None else view.pose)
        return self.api.scene.add_camera_frustum(path, fov, aspect, scale=self.scale * size, color=color,
                                                    wxyz=wxyz, position=pos, thickness=2.0,
                                                    thickness_units="screen")

    def _draw_visibility(self, rv: ReferenceView) -> None:
        """Visible and removed frustum points in the world (a display sample), and the shell around the camera.
        Nothing is sent when the visibility is the one drawn (an edit of the lift only)."""
        scene, visibility = self.api.scene, rv.stages.visibility
        if visibility is self._drawn_visibility:
            return
        self._drawn_visibility = visibility
        v = self.model.refs[rv.name]
        rows, vis = self._frustum_sample(visibility)
        centre = v.pose.center
        # Positions relative to the camera keep float16 precise.
        pts = (self.model.points(visibility.frustum_idx[rows]) - centre).astype(np.float16)
        size = self.point_size * 1.2  # a little larger than the cloud, drawn over it
        self._visible = scene.add_point_cloud("/visibility/visible", pts[vis], draw.VISIBLE, point_size=size,
                                              position=centre, precision="float16")
        self._hidden = scene.add_point_cloud("/visibility/hidden", pts[~vis], draw.HIDDEN, point_size=size,
                                             position=centre, precision="float16",
                                             visible=bool(self.gui.show_hidden.value))
        self._sync_shell(rv)

    def _frustum_sample(self, visibility) -> tuple[np.ndarray, np.ndarray]:
        """(rows of the frustum points drawn, their visible flags): the display sample that the
        points and the shell share."""
        rows = display_indices(len(visibility.frustum_idx), self.model.max_frustum_points, seed=1)
        return rows, visibility.visible[rows]

    def _sync_toggles(self, rv: ReferenceView, toggles: tuple) -> None:
        # Only what changed: every scene message costs the page a WebGL frame.
        if self._cloud.visible != toggles[0]:
            self._cloud.visible = toggles[0]
        if self._hidden is not None and self._hidden.visible != toggles[1]:
            self._hidden.visible = toggles[1]
        for name, h in self._frustums.items():
            on = toggles[3] or name == rv.name
            if h.visible != on:
                h.visible = on
        for h in self._query_frustums:
            if h.visible != toggles[3]:
                h.visible = toggles[3]
        if not rv.preview:
            self._sync_shell(rv)

    def _sync_shell(self, rv: ReferenceView) -> None:
        """The shell-compressed frustum points around the reference's camera, sent only while shown."""
        visibility = rv.stages.visibility
        want = visibility if self.gui.show_shell.value and visibility.shelled is not None else None
        if want is self._drawn_shell:
            return
        if self._shell is not None:
            self._shell.remove()
            self._shell = None
        self._drawn_shell = want
        if want is None:
            return
        v = self.model.refs[rv.name]
        rows, vis = self._frustum_sample(visibility)
        # Only the ratio s_min/s_max matters: draw the outer radius at a size readable in the scene.
        k = 3.0 * self.scale / float(rv.config.visibility.s_max)
        colors = np.where(vis[:, None], np.array(draw.VISIBLE, np.uint8), np.array(draw.HIDDEN, np.uint8))
        wxyz, pos = draw.wxyz_position(v.pose)
        self._shell = self.api.scene.add_point_cloud(
            "/visibility/shell", (visibility.shelled[rows] * k).astype(np.float16), colors,
            point_size=self.point_size * 0.5, wxyz=wxyz, position=pos, precision="float16")

    def _inspector_depth(self) -> float:
        return 1.2 * self.scale

    def _draw_inspector(self, rv: ReferenceView, image: np.ndarray) -> None:
        """The inspector image on the selected reference's image plane; a click there picks the
        keypoint nearest the clicked pixel."""
        v = self.model.refs[rv.name]
        if self._inspector is not None and self._inspector_of == rv.name:
            self._inspector.image = image
            return
        if self._inspector is not None:
            self._inspector.remove()
        wxyz, pos, w, h = draw.image_plane(v.camera, v.pose, self._inspector_depth())
        self._inspector = self.api.scene.add_image("/inspector", image, w, h, format="jpeg", jpeg_quality=85,
                                                      wxyz=wxyz, position=pos, cast_shadow=False,
                                                      receive_shadow=False)
        self._inspector_of = rv.name
        self._inspector.on_click(lambda e, name=rv.name: self.pick_pixel(name, e.ray_origin, e.ray_direction))

    def pick_pixel(self, name: str, origin, direction) -> None:
        """A click on the inspector image: select the keypoint nearest the pixel it hit."""
        rv = self.state.view
        if rv is None or rv.name != name:
            return
        v = self.model.refs[name]
        uv = draw.ray_pixel(v.camera, v.pose, self._inspector_depth(), origin, direction)
        if uv is None:
            return
        self.gui.pixel.value = f"{uv[0]:.1f}, {uv[1]:.1f}"
        try:
            self.gui.keypoint.value = self.model.nearest_keypoint(rv, uv)
        except LimlocError as e:
            self._show_messages([str(e)])

    def view_from_reference(self, client) -> None:
        """Put a client's camera at the selected reference, looking as it looks."""
        rv = self.state.view
        if rv is None or client is None:
            return
        v = self.model.refs[rv.name]
        fov, _ = fov_aspect(v.camera)
        with client.atomic():
            client.camera.fov = fov
            client.camera.position = v.pose.center
            client.camera.look_at = v.pose.center + v.pose.viewing_direction * self._inspector_depth()
            client.camera.up_direction = -v.pose.R[1]

    def _draw_keypoint(self, rv: ReferenceView, kp: int) -> None:
        """One keypoint's occlusion story: its ray, the frustum points near the ray (visible /
        removed by visibility), the cloud point it took, its map point, the depth ground truth."""
        g, scene = self.gui, self.api.scene
        for h in self._kp_nodes:
            h.remove()
        self._kp_nodes = []
        if kp < 0:
            g.keypoint_info.content = "pick a keypoint by index, or type a pixel and press *Nearest keypoint*"
            return
        info = self.model.keypoint_info(rv, kp)
        v = self.model.refs[rv.name]
        c = v.pose.center
        fr = rv.stages.frustum
        if info.point is not None:
            end = info.point
        else:
            far = float(np.percentile(fr.z, 95)) if fr is not None and len(fr.z) else 3 * self.scale
            end = draw.image_plane_points(v.camera, v.pose, np.array([info.uv]), far)[0]
        add = self._kp_nodes.append
        add(scene.add_line_segments("/lift/ray", np.array([[c, end]]), draw.RAY, thickness=3.0,
                                    thickness_units="screen"))
        if fr is not None:
            near = np.flatnonzero(np.hypot(fr.u - info.uv[0], fr.v - info.uv[1]) <= draw.RAY_NEAR_PX)
            vis = rv.stages.visibility.visible[near]
            pts = self.model.points(fr.idx[near])
            for path, sel, color in (("/lift/near_visible", vis, draw.VISIBLE), ("/lift/near_removed", ~vis, draw.HIDDEN)):
                if sel.any():
                    add(scene.add_point_cloud(path, pts[sel].astype(np.float32), color,
                                              point_size=self.point_size * 2.2))
        if info.cloud_point is not None:
            add(scene.add_icosphere("/lift/cloud_point", radius=self.point_size * 2.5, color=draw.RAY,
                                    position=info.cloud_point))
            add(scene.add_icosphere("/lift/map_point", radius=self.point_size * 1.5, color=draw.MAP_POINT,
                                    position=info.point))
        if info.gt_depth is not None:
            gt = draw.image_plane_points(v.camera, v.pose, np.array([info.uv]), info.gt_depth)[0]
            add(scene.add_icosphere("/lift/ground_truth", radius=self.point_size * 1.5, color=draw.GROUND_TRUTH,
                                    position=gt))
        lines = [f"keypoint **{kp}** at ({info.uv[0]:.1f}, {info.uv[1]:.1f}): **{info.fate_label}** "
                 f"(`{BY_ID[info.fate].key}`, lift {info.reason})"]
        if info.point_idx >= 0:
            which = "the map's Point3D" if rv.as_built else "its point under the edited config"
            lines.append(f"- cloud point #{info.point_idx}, {info.pixel_px:.2f} px from the keypoint; "
                         f"{which} at depth **{info.depth:.3f} m**")
        if info.gt_depth is not None:
            err = info.depth_error
            lines.append(f"- ground-truth depth {info.gt_depth:.3f} m" +
                         (f", error **{100 * err:+.1f} cm**" if err is not None else ""))
        if info.observers:
            more = f" (+{len(info.observers) - 8} more)" if len(info.observers) > 8 else ""
            lines.append(f"- also observed by {len(info.observers)}: {', '.join(info.observers[:8])}{more}")
        lines.append(f"- near the ray (<= {draw.RAY_NEAR_PX:g} px): visible points in "
                     f"<span style='color:rgb{draw.VISIBLE}'>this colour</span>, removed ones in "
                     f"<span style='color:rgb{draw.HIDDEN}'>this</span>")
        g.keypoint_info.content = "\n".join(lines)

    def _draw_localization(self, loc: Localization) -> None:
        scene, st = self.api.scene, self.state
        for h in self._loc_nodes:
            h.remove()
        self._loc_nodes = []
        v = None if loc.uploaded else self.model.queries[loc.name]
        base = f"/queries/{_node(loc.name)}" if v is not None else "/upload"
        if loc.pose is not None:
            self._loc_nodes.append(self._add_frustum(f"{base}/estimate", v, draw.QUERY_EST, 0.8, pose=loc.pose,
                                                     camera=loc.camera))
        anchor = loc.pose if loc.pose is not None else (v.pose if v is not None else None)
        res = loc.result
        mask = res.inlier_mask if res.inlier_mask is not None else np.zeros(0, bool)
        if anchor is not None and mask.any():
            # The Localizer's own inliers, from the image plane to their map points.
            start = draw.image_plane_points(loc.camera, anchor, res.points2d[mask], self.scale * 0.8)
            seg = np.stack([start, res.points3d[mask]], axis=1)
            self._loc_nodes.append(scene.add_line_segments(f"{base}/inliers", seg, draw.INLIER, thickness=1.0,
                                                           thickness_units="screen"))
        st.localization = loc
        st.retrieved = frozenset(n for n, _ in loc.retrieved)
        n_in = int(mask.sum())
        lines = [f"{'photo' if loc.uploaded else 'query'} **{loc.name}**: "]
        if loc.pose is None:
            lines[0] += f"**not localized** — {loc.reason}"
        elif loc.error is not None:
            lines[0] += f"error **{loc.error[0]:.1f} cm / {loc.error[1]:.2f} deg**"
        else:
            lines[0] += "localized (no ground truth to compare)"
        lines.append(f"- inliers {n_in} of {len(mask)} 2D-3D correspondences")
        lines.append(f"- retrieved: {', '.join(n for n, _ in loc.retrieved[:10])}")
        lines.append(f"- {loc.seconds:.2f} s")
        self.gui.localize_info.content = "\n".join(lines)

    def _needs_preview(self, name: str, config: BuildConfig) -> bool:
        try:
            return self.model.needs_preview(name, config)
        except LimlocError:
            return False

    # ------------------------------------------------------------------ slow jobs (worker threads)

    def _full_resolution_job(self, name: str, config: BuildConfig) -> None:
        """The exact result after a preview, unless the controls have moved on."""
        try:
            if self.view_key() != (name, config):
                return
            self._full = self.model.reference_view(name, config)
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

    @property
    def thumbnails(self) -> bool:
        """Photos on the reference frustums (at most --max-thumbnails references)."""
        return len(self.model.refs) <= self.max_thumbnails

    def _draw_thumbnails(self) -> None:
        if not self.thumbnails:
            return
        try:
            for name, h in self._frustums.items():
                h.image = draw.thumbnail(self.model.refs[name].load_image())
        except Exception:
            log.exception("thumbnails failed")

    def _upload_job(self, name: str, content: bytes, focal_px: float, fov_deg: float) -> None:
        try:
            image = decode_upload(name, content)
            camera = upload_camera(image.shape[1], image.shape[0], focal_px, fov_deg)
            if not self.model.map_ready:
                self.model.localizer(progress=lambda msg: setattr(
                    self.gui.localize_info, "content", f"localizing the photo: {msg}…"))
            loc = self.model.localize_image(name, image, camera, uploaded=True)
            with self._lock, self.api.atomic():
                self._draw_localization(loc)
                self._sync_frustum_colors()
        except LimlocError as e:
            self.gui.localize_info.content = f"**⚠** photo not localized: {e}"
        except Exception as e:
            log.exception("photo localization failed")
            self.gui.localize_info.content = f"**⚠** photo localization failed: {e.__class__.__name__}: {e}"
        finally:
            self.request_sync()

    def _localize_job(self, name: str) -> None:
        try:
            if not self.model.map_ready:
                self.model.localizer(progress=lambda msg: setattr(
                    self.gui.localize_info, "content", f"localizing **{name}**: {msg}…"))
            loc = self.model.localize(name)
            with self._lock, self.api.atomic():
                self._draw_localization(loc)
                self._sync_frustum_colors()
        except Exception as e:
            log.exception("localization failed")
            self.gui.localize_info.content = f"**⚠** localization failed: {e}"
        finally:
            self.gui.localize.disabled = False
            self.request_sync()


class ViewerApp(Session):
    """A viewer with one session that every browser shares: what scripts, tests and benchmarks
    drive directly (``app.gui``, ``app.sync()``); ``limloc view`` gives each browser its own."""

    def __init__(self, dataset_path=None, map_dir=None, host: str = "127.0.0.1", port: int = 8080,
                 max_points: int = DEFAULT_CLOUD_POINTS, cache_dir=None, build_map: bool | None = None, **kwargs):
        viewer = Viewer(dataset_path, map_dir, host, port, max_points, cache_dir, build_map, per_client=False,
                        **kwargs)
        self.server = viewer.server
        super().__init__(viewer, viewer.server, SHARED_SESSION)

    @property
    def url(self) -> str:
        return self.viewer.url

    @property
    def prepare(self) -> bool:
        return self.viewer.prepare

    def stop(self) -> None:
        self.viewer.stop()

    def wait_idle(self, timeout: float | None = None) -> None:
        self.viewer.wait_idle(timeout)


def serve(dataset_path=None, map_dir=None, host: str = "127.0.0.1", port: int = 8080, block: bool = True,
          max_points: int = DEFAULT_CLOUD_POINTS, cache_dir=None, build_map: bool | None = None,
          **kwargs) -> Viewer:
    """Start the viewer on a dataset (default: the embedded demo scene), a session per browser.

    With block=True, serve until interrupted (Ctrl-C), then stop; otherwise return the running viewer.
    """
    app = Viewer(dataset_path, map_dir, host, port, max_points, cache_dir, build_map, **kwargs)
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
