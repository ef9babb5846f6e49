"""Virtual image rendering: pixel placement, z-buffering, pixel-centre convention."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.errors import LimlocError
from limloc.virtual_image import (MAX_LOCAL_FACTOR, VirtualImageConfig, estimate_local_spacing, estimate_spacing,
                                  local_spacing, render_virtual_image, spacing_sample, splat_radii)

# fx = fy = 100, principal point (50.5, 40.5) in COLMAP's convention = (50, 40) in ours.
CAM = Camera("PINHOLE", 100, 80, (100.0, 100.0, 50.5, 40.5))
FISHEYE = Camera("OPENCV_FISHEYE", 100, 80, (40.0, 40.0, 50.5, 40.5, 0.1, -0.02, 0.0, 0.0))


def _at_pixel(u: float, v: float, z: float = 2.0) -> np.ndarray:
    """The camera-frame point that CAM projects to (u, v) at depth z."""
    return np.array([(u - 50.0) * z / 100.0, (v - 40.0) * z / 100.0, z])


def test_known_point_lands_at_its_pixel():
    xyz = np.stack([_at_pixel(10.0, 20.0), _at_pixel(70.0, 5.0, 3.0)])
    vimg = render_virtual_image(xyz, np.array([0, 1]), CAM, Pose.identity())
    assert vimg.index.shape == (80, 100) and vimg.index.dtype == np.int64
    assert vimg.depth.dtype == np.float32
    assert vimg.index[20, 10] == 0 and vimg.index[5, 70] == 1
    assert vimg.depth[20, 10] == pytest.approx(2.0) and vimg.depth[5, 70] == pytest.approx(3.0)
    assert (vimg.index >= 0).sum() == 2 and (vimg.depth > 0).sum() == 2


@pytest.mark.parametrize("u,col", [(10.0, 10), (10.49, 10), (10.51, 11), (9.51, 10)])
def test_pixel_centre_convention(u, col):
    vimg = render_virtual_image(_at_pixel(u, 20.0)[None], np.array([0]), CAM, Pose.identity())
    assert np.argwhere(vimg.index == 0).tolist() == [[20, col]]


def test_nearer_point_wins_in_any_order():
    xyz = np.stack([_at_pixel(30.2, 30.1, 4.0), _at_pixel(29.8, 29.9, 2.0), _at_pixel(30.0, 30.0, 3.0)])
    for order in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        vimg = render_virtual_image(xyz, np.array(order), CAM, Pose.identity())
        assert vimg.index[30, 30] == 1 and vimg.depth[30, 30] == pytest.approx(2.0)


def test_equal_depth_tie_is_deterministic():
    xyz = np.stack([_at_pixel(30.2, 30.0), _at_pixel(29.8, 30.0)])
    a = render_virtual_image(xyz, np.array([0, 1]), CAM, Pose.identity())
    b = render_virtual_image(xyz, np.array([1, 0]), CAM, Pose.identity())
    assert a.index[30, 30] == b.index[30, 30] == 0


def test_zbuffer_pixels_keeps_the_smallest_id_at_the_nearest_depth():
    """Many points a pixel, depths tied often, ids in any order: each pixel's nearest depth and the
    smallest id there (brute force)."""
    from limloc.virtual_image import zbuffer_pixels

    rng = np.random.default_rng(2)
    w, h, n = 9, 7, 2000
    pix = np.stack([rng.integers(0, w, n), rng.integers(0, h, n)], axis=1)
    depth = rng.choice([1.0, 1.5, 2.0], n)
    ids = rng.permutation(10 * n)[:n]
    index, zbuf = zbuffer_pixels(pix, depth, ids, w, h)
    for v in range(h):
        for u in range(w):
            here = (pix[:, 0] == u) & (pix[:, 1] == v)
            if not here.any():
                assert index[v, u] == -1 and zbuf[v, u] == 0
                continue
            z = depth[here].min()
            assert zbuf[v, u] == z and index[v, u] == ids[here & (depth == z)].min()


def test_only_listed_points_are_drawn_and_outside_ones_dropped():
    xyz = np.stack([_at_pixel(10, 10), _at_pixel(20, 20), _at_pixel(-3, 10), [0.0, 0.0, -1.0]])
    vimg = render_virtual_image(xyz, np.array([1, 2, 3]), CAM, Pose.identity())
    assert sorted(vimg.index[vimg.index >= 0].tolist()) == [1]
    empty = render_virtual_image(xyz, np.zeros(0, np.int64), CAM, Pose.identity())
    assert (empty.index == -1).all() and (empty.depth == 0).all()


def test_pose_is_cam_from_world():
    world = np.array([[1.0, 2.0, 3.0]])
    pose = Pose(np.eye(3), -world[0] + _at_pixel(60.0, 30.0))  # moves the point to (60, 30)
    vimg = render_virtual_image(world, np.array([0]), CAM, pose)
    assert vimg.index[30, 60] == 0


def test_fisheye_uses_the_model():
    p = np.array([[0.9, -0.5, 1.0]])  # far off-axis, where distortion matters
    uv, ok = FISHEYE.project(p)
    assert ok[0]
    col, row = np.floor(uv[0] + 0.5).astype(int)
    vimg = render_virtual_image(p, np.array([0]), FISHEYE, Pose.identity())
    assert vimg.index[row, col] == 0
    # A pinhole with the same K would put it elsewhere.
    pin = Camera("PINHOLE", 100, 80, FISHEYE.params[:4])
    uvp, _ = pin.project(p)
    assert np.abs(uvp - uv).max() > 2


def test_bad_indices_raise():
    xyz = np.zeros((3, 3)) + [0, 0, 1.0]
    with pytest.raises(LimlocError, match="out of range"):
        render_virtual_image(xyz, np.array([3]), CAM, Pose.identity())
    with pytest.raises(LimlocError, match="integer"):
        render_virtual_image(xyz, np.array([0.5]), CAM, Pose.identity())
    with pytest.raises(LimlocError, match="NaN"):
        render_virtual_image(np.array([[np.nan, 0, 1.0]]), np.array([0]), CAM, Pose.identity())


# ---------------------------------------------------------------------------- splatting

def _grid(step_px: float, z: float, u0: float = 20.0, v0: float = 10.0, n: int = 6) -> np.ndarray:
    """(n*n, 3) camera-frame points on a fronto-parallel grid every step_px pixels at depth z."""
    return np.stack([_at_pixel(u0 + i * step_px, v0 + j * step_px, z) for j in range(n) for i in range(n)])


@pytest.mark.parametrize("occlusion", ["surround", "nearest"])
def test_splat_hides_a_point_seen_through_a_gap(occlusion):
    # A foreground grid at 1 m with a point every 6 px: spacing 6 cm, 6 px at f = 100.
    fg = _grid(6.0, 1.0)
    bg = _at_pixel(20.0 + 2.5 * 6 + 0.2, 10.0 + 2.5 * 6 - 0.3, 3.0)  # centre of a grid cell, far behind
    xyz = np.vstack([fg, bg])
    idx = np.arange(len(xyz))
    col, row = 35, 25
    exact = render_virtual_image(xyz, idx, CAM, Pose.identity())
    assert exact.index[row, col] == len(fg)  # shows through the hole
    vimg = render_virtual_image(xyz, idx, CAM, Pose.identity(), spacing=0.06, splat_scale=1.0, occlusion=occlusion)
    assert len(fg) not in vimg.index
    assert vimg.index[row, col] in range(len(fg)) and vimg.depth[row, col] == pytest.approx(1.0)
    # The grid's interior is covered without holes.
    assert (vimg.index[10:41, 20:51] >= 0).all()


def test_surround_keeps_a_point_just_outside_a_silhouette():
    fg = _grid(6.0, 1.0)  # columns 20..50
    out = _at_pixel(53.0, 25.0, 3.0)  # 3 px right of the last column, inside its discs' reach
    xyz = np.vstack([fg, out])
    vimg = render_virtual_image(xyz, np.arange(len(xyz)), CAM, Pose.identity(), spacing=0.06, splat_scale=1.0)
    assert vimg.index[25, 53] == len(fg) and vimg.depth[25, 53] == pytest.approx(3.0)
    # Plain nearest splatting lets the foreground disc take it (the silhouette grows).
    near = render_virtual_image(xyz, np.arange(len(xyz)), CAM, Pose.identity(), spacing=0.06, splat_scale=1.0,
                                occlusion="nearest")
    assert len(fg) not in near.index


def test_a_slanted_plane_does_not_hide_itself():
    # Depth grows to the right (a wall seen at an angle), points every ~3 px.
    pts = []
    for j in range(20):
        for i in range(20):
            u, v = 10.0 + 3 * i, 10.0 + 3 * j
            pts.append(_at_pixel(u, v, 1.0 + 0.05 * i))
    xyz = np.array(pts)
    vimg = render_virtual_image(xyz, np.arange(len(xyz)), CAM, Pose.identity(), spacing=0.03, splat_scale=2.0,
                                depth_band=0.0)
    assert set(np.unique(vimg.index[vimg.index >= 0])) == set(range(len(xyz)))


def test_radius_shrinks_with_depth():
    r = splat_radii(np.array([0.5, 1.0, 2.0, 4.0, 100.0]), 100.0, 0.02, 1.0, 3.0)
    np.testing.assert_allclose(r, [3.0, 2.0, 1.0, 0.5, 0.5])
    covered = []
    for z in (1.0, 2.0, 8.0):
        vimg = render_virtual_image(_at_pixel(50.0, 40.0, z)[None], np.array([0]), CAM, Pose.identity(),
                                    spacing=0.04, splat_scale=1.0)
        covered.append(int(vimg.occupied.sum()))
        ys, xs = np.nonzero(vimg.occupied)
        assert np.hypot(xs - 50, ys - 40).max() <= 4.0 / z + 1e-9
        assert (vimg.depth[vimg.occupied] == pytest.approx(z)) and (vimg.index[vimg.occupied] == 0).all()
    assert covered[0] > covered[1] > covered[2] == 1


@pytest.mark.parametrize("occlusion", ["surround", "nearest"])
def test_tiny_spacing_is_the_exact_rendering(occlusion):
    rng = np.random.default_rng(0)
    uvz = np.column_stack([rng.uniform(-0.5, 99.4, 500), rng.uniform(-0.5, 79.4, 500), rng.uniform(1, 3, 500)])
    xyz = np.stack([_at_pixel(u, v, z) for u, v, z in uvz])
    idx = np.arange(len(xyz))
    a = render_virtual_image(xyz, idx, CAM, Pose.identity())
    b = render_virtual_image(xyz, idx, CAM, Pose.identity(), spacing=1e-4, occlusion=occlusion)
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.depth, b.depth)


def test_estimate_spacing():
    g = np.arange(30) * 0.02
    x, y = np.meshgrid(g, g)
    plane = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    assert estimate_spacing(plane) == pytest.approx(0.02)
    assert estimate_spacing(plane, sample=50, seed=3) == pytest.approx(0.02)
    # Duplicates say nothing about the spacing.
    assert estimate_spacing(np.vstack([plane, plane])) == pytest.approx(0.02)
    with pytest.raises(LimlocError, match="at least 2"):
        estimate_spacing(plane[:1])
    with pytest.raises(LimlocError, match="coincide"):
        estimate_spacing(np.zeros((5, 3)))


def _grids_with_ties() -> np.ndarray:
    """Two regular grids (many neighbours at equal distances) and a random scatter."""
    g = np.stack(np.meshgrid(np.arange(60), np.arange(60), [0.0]), -1).reshape(-1, 3) * 0.01
    g2 = np.stack(np.meshgrid(np.arange(30), np.arange(30), [0.0]), -1).reshape(-1, 3) * 0.03 + [0.7, 0, 0]
    return np.vstack([g, g2, np.random.default_rng(0).random((2000, 3))])


def test_the_spacings_do_not_depend_on_the_points_order_or_frame():
    """The sample chosen by where the points are, and ties among equidistant neighbours settled by
    the points' values: a shuffled cloud has the same estimate and each point the same spacing; a
    cloud moved 2,000 km the same up to the rounding of its coordinates."""
    xyz = _grids_with_ties()
    s, sp = estimate_local_spacing(xyz)
    assert s == estimate_spacing(xyz)
    small = estimate_spacing(xyz, sample=300, seed=4)  # a sample smaller than the cloud
    rng = np.random.default_rng(1)
    for _ in range(5):
        p = rng.permutation(len(xyz))
        s2, sp2 = estimate_local_spacing(xyz[p])
        assert s2 == s and estimate_spacing(xyz[p]) == s and estimate_spacing(xyz[p], sample=300, seed=4) == small
        np.testing.assert_array_equal(sp2, sp[p])
    # The sample: the same points whatever their order, about the size asked, another per seed;
    # parts of the cloud (a store's tiles) sampled with its corner and size sample what it does.
    corner = xyz.min(axis=0)
    rows = spacing_sample(xyz, corner, len(xyz), 300, 4)
    assert 100 < len(rows) < 600 and (np.diff(rows) > 0).all()
    np.testing.assert_array_equal(np.sort(p[spacing_sample(xyz[p], corner, len(xyz), 300, 4)]), rows)
    assert not np.array_equal(spacing_sample(xyz, corner, len(xyz), 300, 5), rows)
    parts = np.array_split(np.arange(len(xyz)), 7)
    np.testing.assert_array_equal(
        np.concatenate([part[spacing_sample(xyz[part], corner, len(xyz), 300, 4)] for part in parts]), rows)
    np.testing.assert_array_equal(spacing_sample(xyz, corner, len(xyz), len(xyz)), np.arange(len(xyz)))
    far = np.random.default_rng(2).uniform(0, 1, (5000, 3)) * [4, 4, 0.5]
    sf, spf = estimate_local_spacing(far + [2.0e6, -3.0e5, 40.0])
    s0, sp0 = estimate_local_spacing(far)
    assert sf == pytest.approx(s0, rel=1e-7)
    np.testing.assert_allclose(spf, sp0, rtol=1e-6)


def test_nearest_settled_keeps_the_tied_neighbours_of_smallest_hash():
    """On a grid the 5 nearest of a point are itself and 4 of its 8 ring neighbours at distance
    1 and sqrt 2: its 4 edge neighbours, then none of the diagonal ones; with 6, the diagonal
    neighbour of smallest hash, whichever the tree would have found."""
    from scipy.spatial import cKDTree

    from limloc.virtual_image import nearest_settled, point_hash

    g = np.stack(np.meshgrid(np.arange(9.0), np.arange(9.0), [0.0]), -1).reshape(-1, 3)
    tree = cKDTree(g)

    def search(rows, m):
        d, i = tree.query(g[rows], k=m)
        return d.reshape(len(rows), m), i.reshape(len(rows), m)

    centre = np.array([40])  # (4, 4)
    d, i = nearest_settled(search, centre, 6, len(g), lambda j: g[j])
    assert d.shape == (1, 6) and (np.diff(d[0]) >= 0).all()
    ring = np.array([31, 49, 39, 41])  # the edge neighbours
    diag = np.array([30, 32, 48, 50])
    assert set(i[0, :5]) == {40, *ring}
    assert i[0, 5] == diag[np.argmin(point_hash(g[diag]))]
    # Every order of the grid gives the same neighbours (as points).
    for seed in range(3):
        p = np.random.default_rng(seed).permutation(len(g))
        t = cKDTree(g[p])
        pos = np.flatnonzero(p == 40)

        def search_p(rows, m):
            dd, ii = t.query(g[p][rows], k=m)
            return dd.reshape(len(rows), m), ii.reshape(len(rows), m)

        _, ip = nearest_settled(search_p, pos, 6, len(g), lambda j: g[p][j])
        assert set(p[ip[0]].tolist()) == set(i[0].tolist())


def test_local_spacing_follows_the_density():
    # A plane: 1 cm points on x < 0.6 m, 4 cm points on 0.64 <= x < 1.2 m (far fewer of them).
    g = np.arange(0, 0.6, 0.01)
    x, y = np.meshgrid(g, g)
    dense = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    g2 = np.arange(0, 0.6, 0.04)
    x, y = np.meshgrid(0.64 + g2, g2)
    sparse = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    xyz = np.vstack([dense, sparse])
    s = estimate_spacing(xyz)
    assert s == pytest.approx(0.01)
    sp = local_spacing(xyz, s)
    assert sp.shape == (len(xyz),) and sp.dtype == np.float64
    # Never below the cloud's spacing: the dense part keeps it, the sparse part is 4x (away from its border).
    assert sp.min() >= s and np.median(sp[: len(dense)]) == pytest.approx(s)
    inner = (sparse[:, 0] > 0.72) & (sparse[:, 0] < 1.1) & (sparse[:, 1] > 0.08) & (sparse[:, 1] < 0.5)
    np.testing.assert_allclose(sp[len(dense):][inner], 4 * s, rtol=1e-5)
    # Moving the cloud far away changes nothing; the factor is bounded.
    np.testing.assert_allclose(local_spacing(xyz + [3.0e6, -4.0e6, 500.0], s), sp, rtol=1e-6)
    g3 = np.arange(5) * 0.1
    x, y = np.meshgrid(g3, g3)
    far = np.column_stack([x.ravel() + 50.0, y.ravel(), np.full(x.size, 50.0)])  # 10 cm: 10x sparser
    np.testing.assert_allclose(local_spacing(np.vstack([xyz, far]), s)[-len(far):], MAX_LOCAL_FACTOR * s, rtol=1e-12)
    # A surface's border (neighbours on one side) and a few stray points keep the cloud's spacing.
    stray = np.vstack([dense, [[0.3, 0.3, 0.5], [2.0, 2.0, 2.0]]])
    assert (local_spacing(stray, s) == s).all()
    with pytest.raises(LimlocError, match="spacing"):
        local_spacing(xyz, 0.0)


def test_estimate_and_local_spacing_at_once_are_the_two_alone():
    """The build's estimate and per-point spacing searched side by side: the same values as one
    after the other, and the estimate's errors."""
    rng = np.random.default_rng(11)
    xyz = np.vstack([rng.uniform(0, 1, (30000, 3)) * [1, 1, 0.01], rng.uniform(0, 1, (3000, 3)) * 3 + [2, 0, 0]])
    s, sp = estimate_local_spacing(xyz)
    assert s == estimate_spacing(xyz)
    np.testing.assert_array_equal(sp, local_spacing(xyz, s))
    assert sp.max() > s  # the sparse part is raised
    bad = xyz.copy()
    bad[5, 1] = np.nan
    with pytest.raises(LimlocError, match="NaN"):
        estimate_local_spacing(bad)
    with pytest.raises(LimlocError, match="coincide"):
        estimate_local_spacing(np.zeros((5, 3)))


@pytest.mark.parametrize("occlusion", ["surround", "nearest"])
def test_a_sparse_surface_closes_with_its_own_spacing(occlusion):
    # A sparse foreground grid (8 cm: 8 px at 1 m) beside a dense one (1 cm), and a far point
    # behind a hole of the sparse grid. With the cloud's one (dense) spacing its discs leave the
    # hole open; with a spacing per point they close it.
    sparse = _grid(8.0, 1.0, u0=2.0, v0=10.0)
    dense = np.stack([_at_pixel(u, v, 1.0) for v in range(10, 30) for u in range(70, 100)])
    bg = _at_pixel(2.0 + 2.5 * 8 + 0.2, 10.0 + 2.5 * 8 - 0.3, 3.0)
    xyz = np.vstack([sparse, dense, bg])
    b = len(xyz) - 1
    idx = np.arange(len(xyz))
    s = estimate_spacing(xyz)
    assert s == pytest.approx(0.01)
    one = render_virtual_image(xyz, idx, CAM, Pose.identity(), spacing=s, splat_scale=1.0, occlusion=occlusion)
    assert one.index[30, 22] == b
    per_point = local_spacing(xyz, s)
    assert per_point[: len(sparse)].min() == pytest.approx(0.08, rel=1e-3)
    vimg = render_virtual_image(xyz, idx, CAM, Pose.identity(), spacing=per_point, splat_scale=1.0,
                                occlusion=occlusion)
    assert b not in vimg.index
    assert (vimg.index[10:51, 2:43] >= 0).all() and vimg.depth[30, 22] == pytest.approx(1.0)
    # The dense grid is drawn as with the one spacing (its points keep it).
    np.testing.assert_array_equal(vimg.index[10:30, 71:99], one.index[10:30, 71:99])
    with pytest.raises(LimlocError, match="shape"):
        render_virtual_image(xyz, idx, CAM, Pose.identity(), spacing=per_point[:-1])


def test_large_discs_pixel_by_pixel_equal_whole_image_shifts(monkeypatch):
    import limloc.virtual_image as vi

    rng = np.random.default_rng(4)
    depth = np.where(rng.random((60, 80)) < 0.7, rng.uniform(1, 5, (60, 80)), np.inf)
    # Mostly small discs, a few large ones (near or sparse points).
    radius = np.where(np.isfinite(depth), np.where(rng.random((60, 80)) < 0.03, rng.uniform(4, 12, (60, 80)),
                                                   rng.uniform(0.5, 3, (60, 80))), 0.0)
    band = np.where(np.isfinite(depth), rng.uniform(0.0, 0.2, (60, 80)), 0.0)
    split = vi.surrounded(depth, radius, band)
    # The large discs' pairs in steps of any size: a step smaller than one offset's pairs too.
    for step in (1, 97):
        monkeypatch.setattr(vi, "FAR_PAIRS_STEP", step)
        np.testing.assert_array_equal(split, vi.surrounded(depth, radius, band))
    monkeypatch.setattr(vi, "COMMON_REACH_PERCENTILE", 100.0)  # every offset as a whole-image shift
    np.testing.assert_array_equal(split, vi.surrounded(depth, radius, band))
    assert split.any() and not split.all()


def test_the_surround_test_on_float32_depths_is_the_float64_one():
    """float32 depths (the z-buffer's) are compared in float32 against limits rounded up: the same
    pixels as in float64, with depths and limits that tie, nearly tie and differ by one float32 step."""
    import limloc.virtual_image as vi

    rng = np.random.default_rng(8)
    base = rng.choice(np.float32([1.0, 1.5, 2.0, 2.25]), (60, 80))
    # Depths one float32 step either side of a few values; bands that land limits on float32
    # values, between them, and exactly on other pixels' depths.
    step = rng.integers(-1, 2, (60, 80))
    toward = np.select([step > 0, step < 0], [np.float32(np.inf), np.float32(-np.inf)], base)
    depth32 = np.where(rng.random((60, 80)) < 0.85, np.nextafter(base, toward), np.float32(np.inf))
    assert depth32.dtype == np.float32 and (depth32 != base).any() and (depth32 == base).any()
    radius = np.where(np.isfinite(depth32), rng.uniform(0.5, 6, (60, 80)), 0.0)
    band = rng.choice([0.0, 0.25, 0.5, 1e-8, 2.0**-24, 0.1], (60, 80))
    got = vi.surrounded(depth32, radius, band)
    want = vi.surrounded(depth32.astype(np.float64), radius, band)
    np.testing.assert_array_equal(got, want)
    assert got.any() and not got.all()
    # Limits rounded up to float32 stay above every float32 below the float64 limit.
    limit = np.array([1.0 + 1e-12, 1.0 - 1e-12, 1.0, 3.5e38, np.inf, -1e-45])
    up = vi._limit_in(np.dtype(np.float32), limit)
    assert up.dtype == np.float32 and np.all(up >= limit)
    assert np.all(np.nextafter(up, np.float32(-np.inf)) < limit)


def test_splat_config_validation():
    with pytest.raises(LimlocError, match="splat_scale"):
        VirtualImageConfig(splat_scale=0)
    with pytest.raises(LimlocError, match="max_splat_px"):
        VirtualImageConfig(max_splat_px=100)
    with pytest.raises(LimlocError, match="spacing"):
        VirtualImageConfig(spacing=-1.0)
    with pytest.raises(LimlocError, match="occlusion"):
        VirtualImageConfig(occlusion="paint")
    with pytest.raises(LimlocError, match="spacing_mode"):
        VirtualImageConfig(spacing_mode="global")
    with pytest.raises(LimlocError, match="spacing"):
        render_virtual_image(np.zeros((1, 3)) + [0, 0, 1.0], np.array([0]), CAM, Pose.identity(), spacing=0.0)
