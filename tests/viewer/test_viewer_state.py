"""The viewer's state logic without a browser: callbacks' effects, caches, messages."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.reduction import PairMetrics
from limloc.stages import BuildConfig, resolve_config

viewer = pytest.importorskip("limloc_viewer.app")
model_mod = pytest.importorskip("limloc_viewer.model")


@pytest.fixture(scope="module")
def app(demo_dataset, tmp_path_factory, free_port):
    a = viewer.ViewerApp(demo_dataset, port=free_port(), prepare=False,
                         cache_dir=tmp_path_factory.mktemp("viewer-cache"))
    yield a
    a.stop()


@pytest.fixture
def fresh(app):
    """The app with its controls at the defaults and the full-resolution result drawn."""
    app.gui.keypoint.value = -1
    app.reset_to_map()
    app.wait_idle(120)
    app.sync()
    assert app.state.view is not None and not app.state.view.preview
    return app


def test_invalid_shell_shows_message_and_keeps_state(fresh):
    before = fresh.state.view
    fresh.gui.s_min.value = 3.0  # >= s_max
    assert "s_min" in fresh.gui.status.content
    assert fresh.state.view is before
    assert fresh.state.messages
    fresh.gui.s_min.value = 1.0
    fresh.sync()
    assert fresh.gui.status.content == ""
    assert fresh.state.view.config.visibility.s_min == 1.0


def test_defaults_are_build_maps(fresh):
    """Without --map the viewer's state is a default build's config (spacing resolved as a build does)."""
    m = fresh.model
    assert m.map_config == resolve_config(BuildConfig(), m.xyz)[0]
    g = fresh.gui
    assert (g.hpr_exponent.value, g.max_px.value) == (BuildConfig().visibility.hpr_exponent, BuildConfig().lift.max_px)
    rv = fresh.state.view
    assert rv.as_built and rv.config == m.map_config and "as built" in g.built_state.content
    assert g.reset.disabled


def test_exponent_changes_visible_count_and_shows_the_change(fresh):
    n0 = fresh.state.view.counters["visible_points"]
    fresh.gui.hpr_exponent.value = 0.5
    fresh.wait_idle(120)
    fresh.sync()
    rv = fresh.state.view
    assert rv.config.visibility.hpr_exponent == 0.5 and not rv.preview and not rv.as_built
    n = rv.counters["visible_points"]
    assert n < n0
    assert f"visible points: **{n:,}** ({n - n0:+,})" in fresh.gui.counters.content
    assert "edited" in fresh.gui.built_state.content and not fresh.gui.reset.disabled
    fresh.reset_to_map()
    rv = fresh.state.view
    assert rv.as_built and rv.counters["visible_points"] == n0
    assert f"visible points: **{n0:,}**\n" in fresh.gui.counters.content


def test_max_px_relifts_without_new_visibility(fresh):
    vis = fresh.state.view.stages.visibility
    fresh.gui.max_px.value = 3.0
    rv = fresh.state.view
    assert rv.config.lift.max_px == 3.0
    assert rv.stages.visibility is vis  # reused: only the lift depends on max_px


def test_callback_exception_is_shown_and_server_keeps_serving(fresh, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("kaputt")

    monkeypatch.setattr(fresh.model, "reference_view", boom)
    fresh.gui.hpr_exponent.value = 2.0
    assert "RuntimeError: kaputt" in fresh.gui.status.content
    monkeypatch.undo()
    fresh.sync()
    assert fresh.gui.status.content == ""


def test_nearest_keypoint_and_assignment_readout(fresh):
    fresh.gui.pixel.value = "320, 240"
    fresh.pick_nearest_keypoint()
    k = int(fresh.gui.keypoint.value)
    kp = fresh.state.view.features.keypoints
    d = np.hypot(kp[:, 0] - 320, kp[:, 1] - 240)
    assert d[k] == d.min()
    assert f"keypoint **{k}**" in fresh.gui.keypoint_info.content
    assert fresh.state.keypoint_key == (id(fresh.state.view), k)
    # A lifted keypoint on the demo scene reports its depth and the ground-truth error.
    lifted = int(np.flatnonzero(fresh.state.view.stages.lift.lifted)[0])
    fresh.gui.keypoint.value = lifted
    text = fresh.gui.keypoint_info.content
    assert "depth" in text and "error" in text and "lifted" in text


def test_bad_pixel_text_is_a_message(fresh):
    fresh.gui.pixel.value = "abc"
    fresh.pick_nearest_keypoint()
    assert "two numbers" in fresh.gui.status.content


def test_rir_reselects_from_cached_metrics(fresh):
    names = tuple(fresh.model.refs)
    n = len(names)
    # Two pairs in one cell: (0, 1) very similar, (2, 3) less so.
    metrics = PairMetrics(names, np.zeros(n, np.int64), np.arange(n, 0, -1).astype(np.int64),
                          np.array([0, 2]), np.array([1, 3]), np.array([0.99, 0.8]), np.array([500, 500]), 0.5)
    cell = float(fresh.gui.cell_size.value)
    fresh.model._metrics[cell] = metrics
    fresh.state.rir = None
    fresh.gui.cos_threshold.value = 0.9
    fresh.sync()
    assert "removed: **1**" in fresh.gui.rir_info.content
    fresh.gui.cos_threshold.value = 0.7
    assert "removed: **2**" in fresh.gui.rir_info.content
    assert fresh.state.colors[names[3]] == viewer.draw.REMOVED


def test_view_command_is_registered():
    from limloc.cli import build_parser

    args = build_parser().parse_args(["view", "--port", "0"])
    assert args.dataset is None and args.host == "127.0.0.1" and args.func.__module__ == "limloc.commands.view"


def test_image_plane_and_click_pixel_round_trip(fresh):
    """A ray through a pixel meets the inspector's image plane at that pixel; the plane is where the
    camera's image is at that depth (its centre on the principal ray, its size the image's)."""
    draw = viewer.draw
    v = next(iter(fresh.model.refs.values()))
    cam, pose, d = v.camera, v.pose, 0.7
    for uv in ([10.0, 20.0], [cam.width - 3.2, cam.height - 1.7], [cam.width / 2, cam.height / 3]):
        ray = cam.unproject(np.array([uv]))[0] @ pose.R  # world direction
        got = draw.ray_pixel(cam, pose, d, pose.center, ray)
        np.testing.assert_allclose(got, uv, atol=1e-6)
    assert draw.ray_pixel(cam, pose, d, pose.center, -pose.viewing_direction) is None  # behind
    _, pos, w, h = draw.image_plane(cam, pose, d)
    np.testing.assert_allclose(w / h, cam.width / cam.height * cam.focal_lengths[1] / cam.focal_lengths[0])
    centre = pose.transform(pos[None])[0]
    assert abs(centre[2] - d) < 1e-9


def test_click_on_the_inspector_picks_the_keypoint(fresh):
    rv = fresh.state.view
    v = fresh.model.refs[rv.name]
    k = len(rv.features) // 3
    ray = v.camera.unproject(rv.features.keypoints[k:k + 1].astype(np.float64))[0] @ v.pose.R
    fresh.pick_pixel(rv.name, v.pose.center, ray)
    assert int(fresh.gui.keypoint.value) == k
    assert f"keypoint **{k}**" in fresh.gui.keypoint_info.content


def test_inspector_layers(fresh):
    for layer in viewer.draw.LAYERS:
        fresh.gui.layer.value = layer
        fresh.sync()
        assert fresh.state.panel_key[3] == layer and fresh.gui.status.content == ""
        assert ("ground truth" in fresh.gui.colour_bar.content) == (layer == "depth error")
    fresh.gui.layer.value = "photo"
    fresh.gui.show_keypoints.value = False
    with_kp = viewer.draw.compose_panel(fresh.state.layers[1], 0.0, None, "photo", True)
    without = viewer.draw.compose_panel(fresh.state.layers[1], 0.0, None, "photo", False)
    assert (with_kp != without).any() and (without == fresh.state.layers[1].image).all()
    fresh.gui.show_keypoints.value = True


def test_shell_is_sent_only_while_shown(fresh):
    """The shell (many points near the 3D camera, costly in software WebGL) is off by default."""
    g = fresh.gui
    assert not g.show_shell.value and fresh._shell is None
    g.show_shell.value = True
    vis = fresh.state.view.stages.visibility
    n = min(len(vis.frustum_idx), fresh.model.max_frustum_points)
    assert fresh._shell is not None and len(fresh._shell.points) == n
    g.show_shell.value = False
    assert fresh._shell is None


def test_preview_redraws_the_panel_and_the_exact_result_the_3d_view(demo_dataset, tmp_path, free_port):
    import threading

    a = viewer.ViewerApp(demo_dataset, port=free_port(), prepare=False, cache_dir=tmp_path, preview_points=300)
    gate = threading.Event()
    try:
        a.wait_idle(120)
        a.sync()
        visible0, inspector_image0 = a._visible, a._inspector.image
        base = a.state.view.baseline
        a._full_jobs.submit(gate.wait, 60)  # hold the exact result back until the preview is checked
        a.gui.hpr_exponent.value = 0.5
        rv = a.state.view
        assert rv.preview and rv.config.visibility.hpr_exponent == 0.5
        assert rv.counters["frustum_points"] == 300
        # The 3D scene still shows the last exact result; the panel shows the preview's estimate.
        assert a._visible is visible0 and a._inspector.image is inspector_image0
        est = round(rv.counters["visible_points"] / 300 * base["frustum_points"])
        assert f"visible points ≈ **{est:,}**" in a.gui.counters.content
        assert "lifted" not in a.gui.counters.content
        gate.set()
        a.wait_idle(120)
        a.sync()
        rv = a.state.view
        assert not rv.preview and rv.config.visibility.hpr_exponent == 0.5
        exact = a.model.stages(rv.name, rv.config)
        assert rv.stages is exact and a._visible is not visible0
        assert len(a._visible.points) + len(a._hidden.points) == min(len(exact.visibility.frustum_idx),
                                                                      a.model.max_frustum_points)
        assert f"visible points: **{rv.counters['visible_points']:,}**" in a.gui.counters.content
    finally:
        gate.set()
        a.stop()


def test_thumbnails_follow_their_budget(fresh, demo_dataset, tmp_path, free_port):
    """Frustums carry their photos up to --max-thumbnails references, none past it (software WebGL)."""
    fresh._draw_thumbnails()
    assert len(fresh._frustums) <= viewer.DEFAULT_MAX_THUMBNAILS
    assert all(h.image is not None for h in fresh._frustums.values())
    a = viewer.ViewerApp(demo_dataset, port=free_port(), cache_dir=tmp_path, build_map=False,
                         max_thumbnails=len(fresh._frustums) - 1)
    try:
        a.wait_idle(120)
        assert not a.thumbnails and all(h.image is None for h in a._frustums.values())
        assert "frustum thumbnails: off" in a.gui.scene_info.content
    finally:
        a.stop()


def _demo_jpeg(demo_dataset) -> bytes:
    return next((demo_dataset / "query" / "images").iterdir()).read_bytes()


def test_upload_decoding_of_random_and_mangled_bytes(demo_dataset):
    """Whatever an upload holds, decoding gives a grayscale image or a LimlocError naming the file."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from limloc.errors import LimlocError

    jpeg = _demo_jpeg(demo_dataset)

    @st.composite
    def uploads(draw):
        kind = draw(st.sampled_from(["random", "truncated", "flipped"]))
        if kind == "random":
            return draw(st.binary(max_size=4096))
        if kind == "truncated":
            return jpeg[: draw(st.integers(0, len(jpeg)))]
        data = bytearray(jpeg)
        for i in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=20)):
            data[i] ^= 0xFF
        return bytes(data)

    @settings(max_examples=80, deadline=None, derandomize=True, database=None)
    @given(uploads())
    def check(content):
        try:
            img = model_mod.decode_upload("photo.jpg", content)
        except LimlocError as e:
            assert str(e).startswith("photo.jpg: ") and "\n" not in str(e)
            return
        assert img.dtype == np.uint8 and img.ndim == 2 and img.size > 0

    check()


def test_a_mangled_upload_is_a_reason_and_the_session_lives(fresh, demo_dataset):
    """A photo that decodes to garbage is localized or refused with a reason, and the app keeps serving."""
    jpeg = bytearray(_demo_jpeg(demo_dataset))
    rng = np.random.default_rng(0)
    for i in rng.integers(len(jpeg) // 4, len(jpeg), 200):
        jpeg[i] ^= 0x5A
    for name, content in (("noise.jpg", bytes(jpeg)), ("empty.png", b""), ("text.png", b"not an image")):
        fresh._upload_job(name, content, 0.0, 60.0)
        info = fresh.gui.localize_info.content
        # A pose with its inliers, or a one-line reason naming the file; never an unexpected exception.
        assert (info.startswith(f"photo **{name}**: localized") and "inliers" in info
                or info.startswith(f"**⚠** photo not localized: {name}: ")), info
    fresh.gui.hpr_exponent.value = 2.0
    fresh.wait_idle(120)
    fresh.sync()
    assert fresh.state.view.config.visibility.hpr_exponent == 2.0 and not fresh.state.messages


def test_sessions_asking_for_the_same_result_compute_it_once(fresh):
    """Two threads (two browsers' sessions) asking for one new result get the one computed object."""
    import threading
    from dataclasses import replace

    m = fresh.model
    name = list(m.refs)[3]
    cfg = m.map_config
    config = replace(cfg, visibility=replace(cfg.visibility, s_max=float(cfg.visibility.s_max) + 0.7))
    assert not m.has_stages(name, config)
    got, go = [], threading.Barrier(2)

    def ask():
        go.wait()
        got.append(m.stages(name, config))

    threads = [threading.Thread(target=ask) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(got) == 2 and got[0] is got[1]
    assert m.has_stages(name, config) and not m._key_locks
