"""Reference Image Reduction on generated views with known redundancy."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.dataset import View
from limloc.errors import LimlocError
from limloc.features import Features
from limloc.reduction import (
    PairMetrics,
    RIRConfig,
    cell_ids,
    compute_pair_metrics,
    lazy_pair_metrics,
    reduce_views,
    same_cell_pairs,
    select,
    thin_uniformly,
)

CAM = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
RNG = np.random.default_rng(0)
# A world of points all around the origin, each with its own descriptor.
POINTS = RNG.uniform(-6, 6, size=(6000, 3))
POINTS = POINTS[np.linalg.norm(POINTS, axis=1) > 3]
DESC = RNG.normal(size=(len(POINTS), 128)).astype(np.float32)
DESC /= np.linalg.norm(DESC, axis=1, keepdims=True)


def look(center, direction) -> Pose:
    z = np.asarray(direction, float) / np.linalg.norm(direction)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Pose(R, -R @ np.asarray(center, float))


def view_and_features(name, center, direction, keep=1.0, seed=0) -> tuple[View, Features]:
    pose = look(center, direction)
    uv, valid = CAM.project(pose.transform(POINTS))
    valid &= CAM.in_image(uv)
    idx = np.flatnonzero(valid)
    rng = np.random.default_rng(seed)
    idx = idx[rng.random(len(idx)) < keep]
    desc = DESC[idx] + rng.normal(scale=0.01, size=(len(idx), 128)).astype(np.float32)
    kp = (uv[idx] + rng.normal(scale=0.3, size=(len(idx), 2))).astype(np.float32)
    feats = Features(kp, desc, np.ones(len(idx), np.float32), CAM.size)
    return View(name, None, CAM, pose), feats


def run(specs, config=RIRConfig()):
    pairs = [view_and_features(*s) for s in specs]
    views = [v for v, _ in pairs]
    feats = {v.name: f for v, f in pairs}
    metrics = compute_pair_metrics(views, feats, config)
    return metrics, select(metrics, config.cos_threshold, config.min_inliers), feats


def test_same_place_same_direction_removes_the_weaker():
    metrics, sel, feats = run([("a", [0, 0, 0], [1, 0, 0], 1.0, 1), ("b", [0, 0, 0], [1, 0, 0], 0.7, 2)])
    assert len(feats["a"]) > len(feats["b"]) > 100
    assert metrics.cos[0] == pytest.approx(1.0) and metrics.inliers[0] > 100
    assert sel.kept_names == ["a"] and sel.removed_names == ["b"]
    r = sel.removals[0]
    assert r["removed"] == "b" and r["kept_partner"] == "a" and r["inliers"] == metrics.inliers[0]


def test_weaker_is_removed_whatever_the_order():
    _, sel, _ = run([("a", [0, 0, 0], [1, 0, 0], 0.6, 1), ("b", [0.05, 0, 0], [1, 0.02, 0], 1.0, 2)])
    assert sel.kept_names == ["b"]


def test_same_place_opposite_directions_both_kept():
    metrics, sel, _ = run([("a", [0, 0, 0], [1, 0, 0], 1.0, 1), ("b", [0, 0, 0], [-1, 0, 0], 0.7, 2)])
    assert metrics.cos[0] == pytest.approx(-1.0)
    assert sel.kept.all()


def test_different_cells_both_kept():
    metrics, sel, _ = run([("a", [0.5, 0.5, 0.5], [1, 0, 0], 1.0, 1), ("b", [0.5, 2.5, 0.5], [1, 0, 0], 0.7, 2)])
    assert len(metrics.i) == 0 and sel.kept.all()


def test_unverified_matches_do_not_count():
    # Same direction, same cell, but the second image's keypoints are shuffled: matches exist
    # by descriptor yet contradict the known relative pose, so F_ij stays small.
    va, fa = view_and_features("a", [0, 0, 0], [1, 0, 0], 1.0, 1)
    vb, fb = view_and_features("b", [0.3, 0, 0], [1, 0, 0], 0.7, 2)
    perm = np.random.default_rng(3).permutation(len(fb))
    fb = Features(fb.keypoints[perm], fb.descriptors, fb.scores, fb.image_size)
    m = compute_pair_metrics([va, vb], {"a": fa, "b": fb})
    assert m.inliers[0] < 20
    assert select(m, 0.9, 100).kept.all()


def sweep_specs():
    # Cameras over two cells, looking roughly the same way: a chain of partial redundancies.
    rng = np.random.default_rng(5)
    specs = []
    for k in range(14):
        c = rng.uniform([0.1, 0.1, 0.1], [3.9, 1.9, 0.5])
        ang = rng.uniform(-0.8, 0.8)
        specs.append((f"img{k:02d}", c, [np.cos(ang), np.sin(ang), 0.1], rng.uniform(0.5, 1.0), k))
    return specs


def sweep_scene(specs=None):
    return run(specs or sweep_specs(), RIRConfig(cell_size=2.0, match_min_cos=0.3))


@pytest.mark.parametrize("selection", ["cover", "pairwise"])
def test_stricter_thresholds_never_remove_more(selection):
    metrics, _, _ = sweep_scene()
    assert (metrics.inliers >= 0).sum() >= 10
    prev = None
    for cos in np.linspace(0.3, 1.0, 15):
        kept = [int(select(metrics, cos, f, 0.0, selection).kept.sum()) for f in (0, 50, 100, 200, 400, 10**9)]
        assert kept == sorted(kept)  # stricter inlier threshold: never fewer kept
        if prev is not None:
            assert all(k >= p for k, p in zip(kept, prev))  # stricter cos: never fewer kept
        prev = kept
        by_overlap = [int(select(metrics, cos, 0, o, selection).kept.sum()) for o in (0.0, 0.1, 0.2, 0.4, 0.7, 1.0)]
        assert by_overlap == sorted(by_overlap)  # stricter overlap: never fewer kept
    assert select(metrics, 0.3, 0, 0.0, selection).kept.sum() < len(metrics.names) == \
        select(metrics, 1.0, 10**9, 0.0, selection).kept.sum()


def test_overlap_is_relative_to_the_smaller_image():
    # b turns about 17 degrees: part of the smaller image is not seen by the other.
    metrics, _, feats = run([("a", [0, 0, 0], [1, 0, 0], 1.0, 1), ("b", [0, 0, 0], [1, 0.3, 0], 0.9, 2)])
    o = metrics.overlap[0]
    small = min(len(feats["a"]), len(feats["b"]))
    assert o == pytest.approx(metrics.inliers[0] / small) and 0.3 < o < 0.9
    assert not select(metrics, 0.9, 0, o).kept.all()
    assert select(metrics, 0.9, 0, min(o + 0.01, 1.0)).kept.all()
    # Without an explicit overlap it is derived from the keypoint counts.
    m2 = PairMetrics(metrics.names, metrics.cells, np.array([1000, 400]), metrics.i, metrics.j,
                     metrics.cos, np.array([100]), metrics.match_min_cos)
    assert m2.overlap.tolist() == [0.25]


def test_partial_view_of_a_wider_image_is_not_redundant_by_overlap():
    # b turns 30 degrees away: many absolute inliers remain, but only part of the view is shared.
    metrics, _, _ = run([("a", [0, 0, 0], [1, 0, 0], 1.0, 1), ("b", [0, 0, 0], [1, 0.58, 0], 0.95, 2)],
                        RIRConfig(match_min_cos=0.5))
    assert metrics.inliers[0] >= 100 and metrics.overlap[0] < 0.5
    assert not select(metrics, 0.8, 100, 0.0).kept.all()
    assert select(metrics, 0.8, 100, 0.5).kept.all()


def sweep_views():
    pairs = [view_and_features(*s) for s in sweep_specs()]
    return [v for v, _ in pairs], {v.name: f for v, f in pairs}


def test_single_pairwise_selection_matches_only_what_it_needs_and_agrees_with_select():
    views, feats = sweep_views()
    full = compute_pair_metrics(views, feats, RIRConfig(cell_size=2.0, match_min_cos=0.3))
    for cos, f, o in [(0.3, 0, 0.0), (0.6, 50, 0.0), (0.8, 100, 0.2), (0.9, 50, 0.5), (0.95, 400, 0.0)]:
        cfg = RIRConfig(cell_size=2.0, cos_threshold=cos, min_inliers=f, min_overlap=o, selection="pairwise")
        lazy_sel, lazy = lazy_pair_metrics(views, feats, cfg)
        eager = select(full, cos, f, o, "pairwise")
        assert lazy_sel.kept_names == eager.kept_names and lazy_sel.removals == eager.removals
        assert (lazy.inliers >= 0).sum() <= (full.cos >= cos).sum()
        matched = lazy.inliers >= 0
        assert (lazy.inliers[matched] == full.inliers[matched]).all()
        # The partial metrics answer their own thresholds only, and no cover selection.
        assert select(lazy, cos, f, o, "pairwise").kept_names == eager.kept_names
        with pytest.raises(LimlocError, match="thresholds"):
            select(lazy, cos, f + 1, o, "pairwise")
        with pytest.raises(LimlocError, match="cover"):
            select(lazy, cos, f, o, "cover")
    # A loose selection matches far fewer pairs than all that pass its cos threshold.
    _, lazy = lazy_pair_metrics(views, feats, RIRConfig(cell_size=2.0, cos_threshold=0.3, min_inliers=0,
                                                        selection="pairwise"))
    assert (lazy.inliers >= 0).sum() < (full.cos >= 0.3).sum()
    sel, _, report = reduce_views(views, RIRConfig(cell_size=2.0, cos_threshold=0.6, min_inliers=50, min_overlap=0.0,
                                                   selection="pairwise"), features=feats, progress=False)
    assert sel.kept_names == select(full, 0.6, 50, 0.0, "pairwise").kept_names
    assert set(report["timings"]) == {"features", "matching"} and report["kept"] == sel.kept_names
    assert report["config"]["selection"] == "pairwise"


def test_single_cover_selection_matches_the_pairs_above_its_cos_and_agrees_with_select():
    views, feats = sweep_views()
    full = compute_pair_metrics(views, feats, RIRConfig(cell_size=2.0, match_min_cos=0.3))
    for cos, f, o in [(0.3, 0, 0.0), (0.6, 50, 0.0), (0.8, 100, 0.2), (0.9, 50, 0.5)]:
        cfg = RIRConfig(cell_size=2.0, cos_threshold=cos, min_inliers=f, min_overlap=o)
        sel, m = lazy_pair_metrics(views, feats, cfg)
        eager = select(full, cos, f, o)
        assert sel.selection == eager.selection == "cover"
        assert sel.kept_names == eager.kept_names and sel.removals == eager.removals
        assert ((m.inliers >= 0) == (m.cos >= cos)).all()  # exactly the pairs it can use
        # Those metrics answer any stricter threshold.
        assert select(m, min(cos + 0.05, 1.0), f + 10, o).kept_names == select(full, min(cos + 0.05, 1.0), f + 10, o).kept_names
    sel, _, report = reduce_views(views, RIRConfig(cell_size=2.0, cos_threshold=0.6, min_inliers=50), features=feats,
                                  progress=False)
    assert sel.kept_names == select(full, 0.6, 50, RIRConfig().min_overlap).kept_names
    assert report["config"]["selection"] == "cover"


def test_cover_keeps_no_more_than_pairwise_and_covers_every_removed_image():
    metrics, _, _ = sweep_scene()
    names = list(metrics.names)
    ok = (metrics.inliers >= 0)
    for cos, f in [(0.3, 0), (0.5, 50), (0.7, 100), (0.9, 200)]:
        cover, pairwise = select(metrics, cos, f), select(metrics, cos, f, 0.0, "pairwise")
        assert cover.kept.sum() <= pairwise.kept.sum()
        assert len(cover.removals) == (~cover.kept).sum()
        for r in cover.removals:
            a, b = sorted((names.index(r["removed"]), names.index(r["kept_partner"])))
            p = np.flatnonzero((metrics.i == a) & (metrics.j == b))[0]
            assert cover.kept[names.index(r["kept_partner"])] and not cover.kept[names.index(r["removed"])]
            assert ok[p] and metrics.cos[p] >= cos and metrics.inliers[p] >= f
    # Somewhere on this chain of partial redundancies the cover is strictly smaller.
    assert any(select(metrics, c, f).kept.sum() < select(metrics, c, f, 0.0, "pairwise").kept.sum()
               for c in (0.3, 0.5, 0.7) for f in (0, 50, 100))


@pytest.mark.parametrize("selection", ["cover", "pairwise"])
def test_every_removed_image_has_a_kept_partner_and_no_cell_empties(selection):
    metrics, _, _ = sweep_scene()
    sel = select(metrics, 0.5, 50, 0.0, selection)
    names = list(metrics.names)
    assert len(sel.removals) == (~sel.kept).sum() > 0
    for r in sel.removals:
        assert sel.kept[names.index(r["kept_partner"])]
        assert r["cos"] >= 0.5 and r["inliers"] >= 50
        if selection == "pairwise":  # the paper's rule: of a redundant pair the image with fewer keypoints goes
            assert r["keypoints_partner"] >= r["keypoints_removed"]
    for c in np.unique(metrics.cells):
        assert sel.kept[metrics.cells == c].any()


def test_deterministic_and_order_independent():
    metrics, _, feats = sweep_scene()
    a = select(metrics, 0.6, 50)
    b = select(metrics, 0.6, 50)
    assert a.kept_names == b.kept_names and a.removals == b.removals
    # Recompute from the views in reverse order: same kept set.
    m2, _, _ = sweep_scene(sweep_specs()[::-1])
    assert sorted(select(m2, 0.6, 50).kept_names) == sorted(a.kept_names)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"cos_threshold": 1.5}, "cos threshold"),
        ({"cos_threshold": float("nan")}, "cos threshold"),
        ({"min_inliers": -1}, "min inliers"),
        ({"cell_size": 0.0}, "cell size"),
        ({"cell_size": float("inf")}, "cell size"),
        ({"grid": "4d"}, "grid"),
        ({"min_overlap": 1.5}, "min overlap"),
        ({"min_overlap": -0.1}, "min overlap"),
        ({"min_overlap": float("nan")}, "min overlap"),
        ({"selection": "random"}, "selection must be one of cover, pairwise"),
    ],
)
def test_invalid_parameters_rejected(kwargs, message):
    with pytest.raises(LimlocError, match=message):
        RIRConfig(**kwargs)


def test_select_rejects_thresholds_outside_cache():
    metrics, _, _ = sweep_scene()
    with pytest.raises(LimlocError, match="lowest value"):
        select(metrics, 0.1, 10)
    with pytest.raises(LimlocError, match="min inliers"):
        select(metrics, 0.9, -5)


def test_cells_and_pairs():
    centers = np.array([[0.1, 0.1, 0.1], [1.9, 0.1, 5.0], [2.1, 0.1, 0.1], [0.5, 0.5, 0.5]])
    c3 = cell_ids(centers, 2.0, "3d")
    assert c3[0] == c3[3] and len({c3[0], c3[1], c3[2]}) == 3
    c2 = cell_ids(centers, 2.0, "2d", up_axis=2)
    assert c2[0] == c2[1] == c2[3] != c2[2]
    i, j = same_cell_pairs(c2)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 3), (1, 3)]


def test_thin_uniformly():
    names = [f"f{k:03d}" for k in range(10)]
    assert thin_uniformly(names, 3) == ["f000", "f004", "f009"] or thin_uniformly(names, 3) == ["f000", "f005", "f009"]
    assert thin_uniformly(names, 10) == names
    with pytest.raises(LimlocError):
        thin_uniformly(names, 0)


def test_reduce_and_build_map_rir_cli(demo_dataset, tmp_path):
    """`limloc reduce` and `build-map --rir` on the demo scene agree and build from the kept images."""
    import json

    from limloc.cli import main

    common = ["--rir-cos", "0.8", "--rir-min-inliers", "60"]
    assert main(["reduce", str(demo_dataset), str(tmp_path / "rir.json"), "--cos", "0.8", "--min-inliers", "60"]) == 0
    report = json.loads((tmp_path / "rir.json").read_text())
    assert 0 < report["kept_count"] < report["images"] == 26
    for r in report["removed"]:
        assert r["cos"] >= 0.8 and r["inliers"] >= 60 and r["kept_partner"] in report["kept"]
    out = tmp_path / "map"
    assert main(["build-map", str(demo_dataset), str(out), "--rir", *common, "--quiet"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert sorted(stats["images"]) == sorted(report["kept"])
    assert json.loads((out / "rir.json").read_text())["kept"] == report["kept"]
    assert main(["reduce", str(demo_dataset), str(tmp_path / "bad.json"), "--cos", "2"]) == 2
    assert not (tmp_path / "bad.json").exists()
