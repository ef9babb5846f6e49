"""Frustum culling, shell compression, Katz HPR, zbuffer and the depth-map ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from limloc.camera import Camera, Pose
from limloc.errors import LimlocError
from limloc.visibility import (
    VisibilityConfig,
    compute_visibility,
    frustum_cull,
    hpr_radius,
    katz_hpr,
    katz_hpr_layers,
    layer_representatives,
    shell_compress,
    visibility_ground_truth,
    zbuffer_visible,
)

CAM = Camera("PINHOLE", 200, 200, (100.0, 100.0, 100.0, 100.0))
FISHEYE = Camera("OPENCV_FISHEYE", 200, 200, (60.0, 60.0, 100.0, 100.0, 0.05, -0.01, 0.0, 0.0))


def _grid(half: float, step: float, z: float, rng) -> np.ndarray:
    g = np.arange(-half, half + 1e-9, step)
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    # Jitter for general position (no exact Qhull ties).
    return p + rng.normal(0.0, step * 0.05, p.shape) * [1.0, 1.0, 0.2]


@pytest.fixture(scope="module")
def two_planes():
    """A small front plane at z=1 in front of a large back plane at z=2 (camera at the origin)."""
    rng = np.random.default_rng(0)
    front = _grid(0.2, 0.01, 1.0, rng)
    back = _grid(0.6, 0.02, 2.0, rng)
    # Back points whose ray passes well inside the front plane's extent (|x/2| < 0.2).
    hidden = (np.abs(back[:, 0]) < 0.35) & (np.abs(back[:, 1]) < 0.35)
    shown = (np.abs(back[:, 0]) > 0.45) | (np.abs(back[:, 1]) > 0.45)
    return np.vstack([front, back]), len(front), hidden, shown


def _visible_mask(vis, n):
    m = np.zeros(n, dtype=bool)
    m[vis.visible_idx] = True
    return m


@pytest.mark.parametrize("mode,fast", [("shell-hpr", False), ("shell-hpr", True), ("hpr", False), ("hpr", True), ("zbuffer", False)])
def test_front_plane_hides_back_plane(two_planes, mode, fast):
    xyz, nf, hidden, shown = two_planes
    cfg = VisibilityConfig(mode=mode, hpr_exponent=3.0, fast=fast)
    vis = compute_visibility(xyz, CAM, Pose.identity(), cfg)
    m = _visible_mask(vis, len(xyz))
    assert m[:nf].mean() > 0.99
    assert m[nf:][hidden].mean() < 0.01
    if fast:
        # A block holding the front plane's edge hides the back points in it: up to
        # fast_block_px (3 px = 6 cm on the back plane) more shadow than the exact path.
        back = xyz[nf:]
        shown = (np.abs(back[:, 0]) > 0.52) | (np.abs(back[:, 1]) > 0.52)
    assert m[nf:][shown].mean() > 0.99


def test_mode_none_keeps_hidden_points(two_planes):
    xyz, nf, hidden, _ = two_planes
    vis = compute_visibility(xyz, CAM, Pose.identity(), VisibilityConfig(mode="none"))
    assert vis.visible.all() and len(vis.frustum_idx) == len(xyz)
    assert vis.shelled is None


def test_shell_hpr_result_fields(two_planes):
    xyz, *_ = two_planes
    vis = compute_visibility(xyz, CAM, Pose.identity(), VisibilityConfig())
    m = len(vis.frustum_idx)
    assert vis.frustum_idx.dtype == np.int64 and vis.visible.shape == (m,)
    assert vis.shelled.shape == (m, 3) and vis.shelled.dtype == np.float32
    r = np.linalg.norm(vis.shelled, axis=1)
    assert r.min() == pytest.approx(1.0, abs=1e-5) and r.max() == pytest.approx(2.0, abs=1e-5)
    assert {"cull", "shell", "hpr", "total"} <= set(vis.timings)
    np.testing.assert_array_equal(vis.visible_idx, vis.frustum_idx[vis.visible])


def test_world_pose_moves_the_viewpoint(two_planes):
    """Seen from behind (camera at z=3 looking at -z) the back plane hides the front one."""
    xyz, nf, _, _ = two_planes
    # cam_from_world: rotate 180 degrees about y, camera centre at (0, 0, 3).
    R = np.diag([-1.0, 1.0, -1.0])
    pose = Pose(R, -R @ np.array([0.0, 0.0, 3.0]))
    vis = compute_visibility(xyz, CAM, pose, VisibilityConfig(hpr_exponent=3.0))
    m = _visible_mask(vis, len(xyz))
    assert m[:nf].mean() < 0.01
    assert m[nf:].mean() > 0.9


def test_shell_compress_keeps_directions_and_order():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(500, 3)) * [2.0, 1.0, 0.5] + [0.0, 0.0, 5.0]
    q = shell_compress(p, 1.5, 2.5)
    d, dq = np.linalg.norm(p, axis=1), np.linalg.norm(q, axis=1)
    np.testing.assert_allclose(q / dq[:, None], p / d[:, None], atol=1e-12)
    assert dq.min() == pytest.approx(1.5) and dq.max() == pytest.approx(2.5)
    np.testing.assert_array_equal(np.argsort(d), np.argsort(dq))
    # Linear in distance, per the paper's eq. 3.
    np.testing.assert_allclose(dq, (d - d.min()) / (d.max() - d.min()) + 1.5, atol=1e-12)


def test_shell_compress_edge_cases():
    q = shell_compress(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 3.0, 0.0]]), 1.0, 2.0)
    np.testing.assert_array_equal(q[0], 0.0)  # no direction: stays at the origin
    np.testing.assert_allclose(np.linalg.norm(q[1:], axis=1), [1.0, 1.0])  # equal distances -> s_min
    assert shell_compress(np.zeros((0, 3)), 1.0, 2.0).shape == (0, 3)


def _hpr_r0(p, s_min, s_max, radius):
    d = np.linalg.norm(p, axis=1)
    a = (s_max - s_min) / (d.max() - d.min())
    b = s_min - a * d.min()
    return (2 * radius - b) / (2 * a)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(8, 300),
    s_min=st.floats(0.05, 5.0),
    thickness=st.floats(0.05, 10.0),
    k=st.floats(0.0, 4.0),
)
def test_shell_hpr_equals_hpr_with_r0(seed, n, s_min, thickness, k):
    """Shell compression + HPR(R) == plain HPR(R0), R0 = (2R - b) / (2a)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, size=(n, 3)) * [2.0, 1.5, 1.0] + [0.0, 0.0, 2.5]
    s_max = s_min + thickness
    radius = s_max * 10**k
    r0 = _hpr_r0(p, s_min, s_max, radius)
    assume(r0 >= np.linalg.norm(p, axis=1).max())
    shelled = katz_hpr(shell_compress(p, s_min, s_max), radius)
    plain = katz_hpr(p, r0)
    # The flipped sets are exactly proportional; allow a Qhull precision tie on near-flat facets.
    assert (shelled != plain).sum() <= 1


def test_hpr_radius_per_mode():
    p = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]])
    assert hpr_radius(p, VisibilityConfig(mode="hpr", hpr_exponent=2)) == pytest.approx(400.0)
    assert hpr_radius(p, VisibilityConfig(s_max=3.0, hpr_exponent=1)) == pytest.approx(30.0)


def test_larger_radius_keeps_more_points():
    rng = np.random.default_rng(5)
    p = rng.normal(size=(2000, 3)) + [0.0, 0.0, 6.0]
    counts = [katz_hpr(p, 12.0 * 10**k).sum() for k in (0.0, 1.0, 2.0, 4.0)]
    assert counts == sorted(counts) and counts[0] < counts[-1]


# ----------------------------------------------------------------------------- degenerate input


def test_katz_few_points_and_origin():
    assert katz_hpr(np.zeros((0, 3)), 1.0).shape == (0,)
    assert katz_hpr(np.array([[0.0, 0.0, 1.0]]), 10.0).tolist() == [True]
    # Same ray: the nearer hides the farther.
    assert katz_hpr(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]), 10.0).tolist() == [True, False]
    # A point at the viewpoint has no direction: never visible, no division warning.
    with np.errstate(all="raise"):
        v = katz_hpr(np.array([[0.0, 0, 0], [0, 0, 1], [0, 1, 1], [1, 0, 1]]), 10.0)
    assert v.tolist() == [False, True, True, True]


def test_katz_points_on_a_plane_through_the_viewpoint():
    """Flat input (Qhull would fail in 3D) is solved in its plane: the near segment hides the far one."""
    x_near = np.linspace(-0.2, 0.2, 21)
    x_far = np.linspace(-0.1, 0.1, 11)
    p = np.vstack(
        [
            np.stack([x_near, np.zeros(21), np.ones(21)], axis=1),
            np.stack([x_far, np.zeros(11), np.full(11, 3.0)], axis=1),
        ]
    )
    v = katz_hpr(p, 3.0 * 10**3)
    assert v[:21].all() and not v[21:].any()


def test_katz_coplanar_points_off_the_viewpoint():
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(-1, 1, (100, 2)), np.full(100, 2.0)])
    assert katz_hpr(p, 2000.0).all()  # a plane seen from the front hides nothing


def test_katz_rejects_small_radius_and_nan():
    with pytest.raises(LimlocError, match="radius"):
        katz_hpr(np.array([[0.0, 0.0, 5.0], [0.0, 1.0, 5.0]]), 2.0)
    with pytest.raises(LimlocError, match="NaN"):
        katz_hpr(np.array([[0.0, 0.0, np.nan]]), 2.0)


@pytest.mark.parametrize("mode", ["shell-hpr", "hpr", "none", "zbuffer"])
def test_degenerate_clouds_do_not_crash(mode):
    cfg = VisibilityConfig(mode=mode)
    empty = compute_visibility(np.zeros((0, 3)), CAM, Pose.identity(), cfg)
    assert empty.frustum_idx.shape == (0,) and empty.visible.shape == (0,)
    three = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0]])
    assert compute_visibility(three, CAM, Pose.identity(), cfg).visible.all()
    # A point at the camera centre is not in the frustum (z <= near).
    at_centre = np.vstack([np.zeros((1, 3)), three])
    vis = compute_visibility(at_centre, CAM, Pose.identity(), cfg)
    assert 0 not in vis.frustum_idx and vis.visible.all()


def test_nan_in_cloud_raises():
    xyz = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]])
    with pytest.raises(LimlocError, match="NaN"):
        compute_visibility(xyz, CAM, Pose.identity())
    with pytest.raises(LimlocError, match="NaN"):
        frustum_cull(np.array([[np.inf, 0.0, 1.0]]), CAM, Pose.identity())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"s_min": 2.0, "s_max": 2.0},
        {"s_min": 3.0, "s_max": 2.0},
        {"s_min": 0.0},
        {"s_min": -1.0},
        {"s_max": float("nan")},
        {"hpr_exponent": -1.0},
        {"mode": "katz"},
        {"near": 0.0},
        {"far": 1e-4},
        {"zbuffer_block_px": 0},
        {"zbuffer_abs_tol": -0.1},
        {"frustum_margin_px": -1.0},
    ],
)
def test_bad_config_raises(kwargs):
    with pytest.raises(LimlocError):
        VisibilityConfig(**kwargs)


def test_shell_compress_rejects_bad_shell():
    with pytest.raises(LimlocError, match="s_min"):
        shell_compress(np.ones((3, 3)), 2.0, 1.0)


# ----------------------------------------------------------------------------- frustum


def test_frustum_cull_pinhole_margin_near_far():
    # Columns: in the image, behind the camera, just outside the right edge (u = 200.5), far away.
    xyz = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.005, 0.0, 1.0], [0.0, 0.0, 50.0]])
    idx, pts = frustum_cull(xyz, CAM, Pose.identity())
    assert idx.tolist() == [0, 3] and idx.dtype == np.int64
    np.testing.assert_allclose(pts, xyz[[0, 3]])
    assert frustum_cull(xyz, CAM, Pose.identity(), margin_px=2.0)[0].tolist() == [0, 2, 3]
    assert frustum_cull(xyz, CAM, Pose.identity(), far=10.0)[0].tolist() == [0]


def test_frustum_cull_fisheye_matches_projection():
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-3, 3, size=(3000, 3))
    idx, pts = frustum_cull(xyz, FISHEYE, Pose.identity())
    uv, ok = FISHEYE.project(xyz)
    expected = np.flatnonzero(ok & FISHEYE.in_image(np.nan_to_num(uv, nan=-1e9)) & (xyz[:, 2] > 1e-3))
    np.testing.assert_array_equal(idx, expected)
    # The fisheye sees beyond the pinhole's 45 degree half-angle.
    assert (np.abs(pts[:, 0] / pts[:, 2]) > 1.2).any()


def test_fisheye_shell_hpr(two_planes):
    xyz, nf, hidden, _ = two_planes
    vis = compute_visibility(xyz, FISHEYE, Pose.identity(), VisibilityConfig())
    m = _visible_mask(vis, len(xyz))
    assert m[:nf].mean() > 0.99 and m[nf:][hidden].mean() < 0.01


# ----------------------------------------------------------------------------- zbuffer, truth


def test_zbuffer_tolerance():
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.02], [0.0, 0.0, 1.5], [0.0, 0.0, 3.0]])
    uv = np.array([[10.0, 10.0], [10.4, 10.2], [11.2, 10.9], [13.0, 10.0]])  # last: another block
    v = zbuffer_visible(pts, uv, block_px=2, abs_tol=0.03, rel_tol=0.02)
    assert v.tolist() == [True, True, False, True]
    # rel_tol dominates at large depth: 2 % of 3 m is 6 cm.
    pts2 = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 3.05]])
    uv2 = np.array([[0.0, 0.0], [1.0, 1.0]])
    assert zbuffer_visible(pts2, uv2, 2, 0.03, 0.02).tolist() == [True, True]
    assert zbuffer_visible(pts2, uv2, 2, 0.03, 0.0).tolist() == [True, False]


def test_visibility_ground_truth():
    depth = np.zeros((4, 5), np.float32)
    depth[1, 2] = 2.0
    depth[2, 3] = 1.0
    pts = np.array([[0, 0, 2.03], [0, 0, 2.05], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]], float)
    uv = np.array([[2.0, 1.0], [1.6, 0.6], [2.6, 2.4], [0.0, 0.0], [7.0, 1.0]])
    truth, valid = visibility_ground_truth(pts, uv, depth, abs_tol=0.03, rel_tol=0.02)
    # 2.03 within max(3 cm, 4 cm); 2.05 not; (2.6, 2.4) -> pixel (3, 2); no depth; outside.
    assert valid.tolist() == [True, True, True, False, False]
    assert truth.tolist() == [True, False, True, False, False]


# ----------------------------------------------------------------------------- fast path


def test_layer_representatives():
    # Block (0, 0): a surface at 1.00-1.01 m and a layer behind it at 1.5 m; block (1, 0) alone.
    uv = np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.2], [1.2, 0.0], [4.0, 0.0]])
    dist = np.array([1.01, 1.0, 1.5, 1.005, 2.0])
    rep, block = layer_representatives(uv, dist, block_px=3.0, abs_tol=0.015, rel_tol=0.01)
    assert dist[rep].tolist() == [1.0, 2.0]
    assert block.tolist() == [0, 0, -1, 0, 1]
    # A gap just over max(abs, rel * d) starts a layer; chained small gaps do not.
    rep, block = layer_representatives(np.zeros((4, 2)), np.array([1.0, 1.014, 1.028, 1.06]))
    assert block.tolist() == [0, 0, 0, -1]
    assert layer_representatives(np.zeros((0, 2)), np.zeros(0))[0].shape == (0,)


def test_fast_path_few_points():
    three = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.3, 1.0]])
    uv, _ = CAM.project(three)
    assert katz_hpr_layers(three, uv, np.linalg.norm(three, axis=1), 1e3).all()
    assert katz_hpr_layers(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), 1e3).shape == (0,)


@pytest.fixture(scope="module")
def demo():
    from limloc.dataset import load_dataset
    from limloc.synthetic import load_scene

    root = Path(__file__).resolve().parents[1] / "assets" / "demo_scene"
    ds = load_dataset(root, check_images=False)
    return ds.cloud.xyz, ds.references, load_scene(root / "scene.json")


def test_fast_path_agrees_with_exact_on_demo_scene(demo):
    """Against ray-cast ground truth, the fast path is no worse than the exact one (precision and recall)."""
    from limloc.synthetic import true_visible_mask

    xyz, refs, scene = demo
    counts = {fast: np.zeros(3) for fast in (False, True)}
    for view in refs[::9]:
        for fast in (False, True):
            vis = compute_visibility(xyz, view.camera, view.pose, VisibilityConfig(fast=fast))
            truth = true_visible_mask(scene, xyz[vis.frustum_idx], view.camera, view.pose, tol=0.01)
            counts[fast] += [(vis.visible & truth).sum(), vis.visible.sum(), truth.sum()]
    (tp0, nv0, nt0), (tp1, nv1, nt1) = counts[False], counts[True]
    assert tp1 / nv1 >= tp0 / nv0 - 0.02
    assert tp1 / nt1 >= tp0 / nt0 - 0.04


def test_fast_path_exact_flag_is_the_plain_katz(two_planes):
    xyz, *_ = two_planes
    cfg = VisibilityConfig(fast=False)
    vis = compute_visibility(xyz, CAM, Pose.identity(), cfg)
    idx, pts = frustum_cull(xyz, CAM, Pose.identity(), cfg.frustum_margin_px)
    want = katz_hpr(shell_compress(pts, cfg.s_min, cfg.s_max), hpr_radius(pts, cfg))
    np.testing.assert_array_equal(vis.visible, want)
    assert {"cull", "shell", "hpr", "total"} <= set(vis.timings)


# ----------------------------------------------------------------------------- shortcuts, same answers


def _occluded_directions(seed=7, step=0.004):
    """Jittered directions (about one per pixel block) on a background plane at 3 m, a tilted
    foreground patch at about 1 m in front of part of it; shell-compressed like the fast path's
    hull input. Returns (flipped (n, 3), rho (n,), dirs (n, 3), points (n, 3), radius)."""
    rng = np.random.default_rng(seed)
    g = np.arange(-0.2, 0.2, step)
    a, b = (x.ravel() + rng.uniform(-0.5, 0.5, x.size) * step for x in np.meshgrid(g, g))
    depth = 3.0 + rng.normal(0, 0.003, len(a))
    fg = (np.abs(a) < 0.08) & (np.abs(b + 0.04) < 0.06)
    depth[fg] = 1.0 + 0.2 * a[fg]
    return _flipped_hull_input(np.stack([a, b, np.ones_like(a)], axis=1) * depth[:, None])


def _flipped_hull_input(xyz):
    """Shell-compressed and flipped as the fast path's hull input: (flipped, rho, dirs, points, radius)."""
    p = shell_compress(xyz, 1.0, 2.0)
    radius = 2.0 * 10**4.25
    d = np.linalg.norm(p, axis=1)
    rho = 2.0 - d / radius
    return p * (rho / d)[:, None], rho, p / d[:, None], p, radius


def _border_interleaved_directions(seed=6, step=0.004):
    """A foreground band along the top edge of the directions, with background points left in its
    outermost row: such a point is still a vertex (its facets run down to the origin) although a
    neighbour rises above it, and only a local hull much wider than the rise angle shows it."""
    rng = np.random.default_rng(seed)
    g = np.arange(-0.2, 0.2, step)
    a, b = (x.ravel() + rng.uniform(-0.5, 0.5, x.size) * step for x in np.meshgrid(g, g))
    depth = 3.0 + rng.normal(0, 0.003, len(a))
    fg = (b > 0.1) & ~((b > g[-1] - step / 2) & (rng.random(len(a)) < 0.3))
    depth[fg] = 1.0 + rng.normal(0, 0.003, fg.sum())
    return _flipped_hull_input(np.stack([a, b, np.ones_like(a)], axis=1) * depth[:, None])


def test_katz_local_hulls_equal_the_full_hull(monkeypatch):
    from limloc import visibility

    flipped, rho, dirs, p, radius = _occluded_directions()
    local = visibility._certified_vertices(flipped, rho, dirs)
    assert local is not None
    full = visibility._hull_vertices(np.vstack([flipped, np.zeros((1, 3))]))
    np.testing.assert_array_equal(np.sort(local), np.sort(full[full < len(flipped)]))
    assert 0 < len(flipped) - len(local) < 100  # the foreground hides some background points
    fast = katz_hpr(p, radius)
    monkeypatch.setattr(visibility, "LOCAL_HULL_MIN_POINTS", 10**12)
    np.testing.assert_array_equal(fast, katz_hpr(p, radius))


def test_katz_local_hulls_grow_past_the_frustum_border(monkeypatch):
    """Background points on the border under a foreground band: their neighbourhoods grow to
    about 0.1 rad (20 times the rise angle) and still give the full hull's vertices."""
    from limloc import visibility

    flipped, rho, dirs, p, radius = _border_interleaved_directions()
    assert np.arccos(rho.min() / rho.max()) < 0.01
    local = visibility._certified_vertices(flipped, rho, dirs)
    assert local is not None
    full = visibility._hull_vertices(np.vstack([flipped, np.zeros((1, 3))]))
    np.testing.assert_array_equal(np.sort(local), np.sort(full[full < len(flipped)]))
    # A neighbourhood over the share limit gives way to the full hull, same answer.
    monkeypatch.setattr(visibility, "LOCAL_HULL_MAX_SHARE", 0.01)
    assert visibility._certified_vertices(flipped, rho, dirs) is None
    monkeypatch.setattr(visibility, "LOCAL_HULL_MAX_SHARE", 0.5)
    monkeypatch.setattr(visibility, "LOCAL_HULL_MAX_ROUNDS", 1)
    assert visibility._certified_vertices(flipped, rho, dirs) is None


def test_katz_local_hulls_give_way_on_dense_input():
    """Every point of a frustum (not one per block): most have neighbours that rise above them."""
    from limloc import visibility

    _, _, dirs, _, radius = _occluded_directions(step=0.01)
    p = np.vstack([dirs * s for s in np.linspace(1.0, 2.0, 12)])
    d = np.linalg.norm(p, axis=1)
    rho = 2.0 - d / radius
    assert visibility._certified_vertices(p * (rho / d)[:, None], rho, p / d[:, None]) is None
    v = katz_hpr(p, radius)
    assert v[: len(dirs)].all() and not v[len(dirs):].any()  # the nearest shell hides the rest


def _layers_reference(uv, dist, block_px, abs_tol, rel_tol):
    """layer_representatives written plainly: a stable sort by (block, distance, index)."""
    blk = np.floor((uv + 0.5) / block_px).astype(np.int64)
    key = blk[:, 1] * (blk[:, 0].max() + 1 - blk[:, 0].min()) + blk[:, 0] - blk[:, 0].min()
    order = np.lexsort((np.arange(len(dist)), dist, key))
    block = np.full(len(dist), -1)
    rep = []
    for i, o in enumerate(order):
        if i == 0 or key[o] != key[order[i - 1]]:
            rep.append(o)
            open_ = True
        elif dist[o] - dist[order[i - 1]] > max(abs_tol, rel_tol * dist[order[i - 1]]):
            open_ = False
        if open_:
            block[o] = len(rep) - 1
    return np.array(rep), block


def _zbuffer_reference(z, uv, block_px, abs_tol, rel_tol):
    pix = np.floor(uv + 0.5).astype(np.int64)
    blk = (pix - pix.min(axis=0)) // block_px
    key = blk[:, 1] * (blk[:, 0].max() + 1) + blk[:, 0]
    zmin = {k: z[key == k].min() for k in np.unique(key)}
    zn = np.array([zmin[k] for k in key])
    return z <= zn + np.maximum(abs_tol, rel_tol * zn)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_layers_and_zbuffer_match_plain_versions(seed):
    rng = np.random.default_rng(seed)
    n = 3000
    uv = rng.uniform(-5.0, 60.0, (n, 2))
    dist = rng.choice([1.0, 1.01, 1.02, 1.5, 1.51, 2.0], n) + rng.normal(0, 0.004, n)
    dist[::7] = dist[3]  # ties: the first point of equal distance represents the block
    uv[::11] = uv[5]
    rep, block = layer_representatives(uv, dist, 3.0, 0.015, 0.01)
    want_rep, want_block = _layers_reference(uv, dist, 3.0, 0.015, 0.01)
    np.testing.assert_array_equal(rep, want_rep)
    np.testing.assert_array_equal(block, want_block)
    pts = np.column_stack([np.zeros((n, 2)), dist])
    for block_px in (1, 2, 3):
        np.testing.assert_array_equal(zbuffer_visible(pts, uv, block_px, 0.03, 0.02),
                                      _zbuffer_reference(dist, uv, block_px, 0.03, 0.02))


def test_visibility_and_frustum_share_the_cull(two_planes):
    from limloc.visibility import visibility_and_frustum

    xyz, *_ = two_planes
    cfg = VisibilityConfig()
    vis, fr = visibility_and_frustum(xyz, CAM, Pose.identity(), cfg, keep_shelled=False)
    idx, pts, uv = frustum_cull(xyz, CAM, Pose.identity(), cfg.frustum_margin_px, return_uv=True)
    np.testing.assert_array_equal(fr.idx, idx)
    np.testing.assert_array_equal(fr.points_cam, pts)
    np.testing.assert_array_equal(fr.uv, uv)
    assert vis.shelled is None
    full = compute_visibility(xyz, CAM, Pose.identity(), cfg)
    np.testing.assert_array_equal(vis.visible, full.visible)
    np.testing.assert_array_equal(full.shelled, shell_compress(pts, cfg.s_min, cfg.s_max).astype(np.float32))
    zb, fz = visibility_and_frustum(xyz, CAM, Pose.identity(), VisibilityConfig(mode="zbuffer"))
    assert fz.x is None and fz.y is None
    np.testing.assert_array_equal(fz.z, pts[:, 2])
    np.testing.assert_array_equal(zb.visible, zbuffer_visible(pts, uv, cfg.zbuffer_block_px, cfg.zbuffer_abs_tol,
                                                              cfg.zbuffer_rel_tol))
