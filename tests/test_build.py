"""The map builder end to end on a few images of the demo scene."""

from __future__ import annotations

import json
import os
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial import cKDTree

from limloc.build import BuildConfig, build_map, compact_points, lift_error_summary, process_reference_image
from limloc.cli import main
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.features import FeatureConfig
from limloc.lift import LiftConfig
from limloc.mapio import load_map, read_features_h5

NAMES = ["ref_000.jpg", "ref_001.jpg", "ref_002.jpg"]
# The demo cloud is a 1.9 cm grid: at 2-3 m a point every 3-5 px, so lifting needs a wider search.
CONFIG = BuildConfig(lift=LiftConfig(max_px=4.0), features=FeatureConfig(max_keypoints=400))


@pytest.fixture(scope="module")
def demo(demo_dataset):
    return load_dataset(demo_dataset)


@pytest.fixture(scope="module")
def built(demo, tmp_path_factory):
    out = tmp_path_factory.mktemp("build") / "map"
    stats = build_map(demo, out, CONFIG, progress=False, names=NAMES)
    return out, stats


def run_of(stats: dict) -> dict:
    """A build's stats["run"] without whether its spacing came from limloc.cache (that depends on
    which build of the session's cache measured the cloud first; tests/test_cache.py pins it)."""
    run = dict(stats["run"])
    assert isinstance(run.pop("spacing_cached"), bool)
    return run


def small_dataset(src: Path, dst: Path, names, with_depth: bool) -> Path:
    """A dataset of a few demo references (files linked, JSON filtered)."""
    ref = dst / "reference"
    (ref / "images").mkdir(parents=True)
    os.symlink(src / "pointcloud.ply", dst / "pointcloud.ply")
    for f in ("intrinsics.json", "extrinsics.json"):
        d = json.loads((src / "reference" / f).read_text())
        (ref / f).write_text(json.dumps({n: d[n] for n in names}))
    for n in names:
        os.symlink(src / "reference" / "images" / n, ref / "images" / n)
        if with_depth:
            (ref / "depth").mkdir(exist_ok=True)
            os.symlink(src / "reference" / "depth" / (n + ".png"), ref / "depth" / (n + ".png"))
    return dst


def test_stats_schema(built):
    out, stats = built
    assert json.loads((out / "stats.json").read_text()) == json.loads(json.dumps(stats))
    assert set(stats["images"]) == set(NAMES)
    for s in stats["images"].values():
        assert set(s) == {"keypoints", "lifted", "lift_ratio", "visible_points", "frustum_points", "fates",
                          "depth_edge_risk", "visibility", "lift_error_m", "seconds", "timings"}
        assert sum(s["fates"].values()) == s["keypoints"]
        risk = s["depth_edge_risk"]
        assert 0 <= risk["count"] <= s["lifted"] and risk["ratio"] == pytest.approx(risk["count"] / s["lifted"])
        assert 0 < s["visibility"]["precision"] <= 1 and 0 < s["visibility"]["recall"] <= 1
        assert s["lift_error_m"]["count"] <= s["lifted"] and s["lift_error_m"]["median"] < 0.05
        assert set(s["timings"]) == {"features", "visibility", "render", "lift", "ground_truth"}
        assert sum(s["timings"].values()) <= s["seconds"]
        assert 0 < s["lifted"] <= s["keypoints"] <= 400
        assert 0 < s["visible_points"] <= s["frustum_points"]
    t = stats["totals"]
    assert set(t) == {"images", "keypoints", "lifted", "lift_ratio", "points3D", "seconds"}
    assert t["images"] == 3 and t["keypoints"] == sum(s["keypoints"] for s in stats["images"].values())
    assert t["lift_ratio"] >= 0.9
    assert 0 < t["points3D"] <= t["lifted"]
    cfg = stats["config"]
    assert cfg["lift"]["max_px"] == 4.0 and cfg["features"]["max_keypoints"] == 400
    assert cfg["visibility"] == json.loads(json.dumps(CONFIG.to_dict()["visibility"]))
    # The spacing is estimated once and recorded (the demo cloud: a jittered 1.9 cm grid).
    assert stats["virtual_image"]["spacing_estimated"] is True
    assert cfg["virtual_image"]["spacing"] == stats["virtual_image"]["spacing"]
    assert 0.008 < stats["virtual_image"]["spacing"] < 0.019
    assert cfg["virtual_image"]["splat"] is True
    v = stats["visibility"]
    assert v["precision"] > 0.8 and v["recall"] > 0.8
    assert 0 <= v["precision_loose"] <= 1 and 0 <= v["recall_loose"] <= 1
    e = stats["lift_error_m"]
    assert e["count"] > 0.9 * t["lifted"]
    assert e["median"] < 0.02 and e["frac_below_0.10"] > 0.95
    assert e["frac_below_0.01"] <= e["frac_below_0.03"] <= e["frac_below_0.10"]
    assert sum(stats["lift_reasons"].values()) == t["keypoints"]
    assert run_of(stats) == {"executor": "local", "workers": 1, "reused": 0, "computed": 3, "lifted_before": 0}


@pytest.fixture(scope="module")
def built_unrefined(demo, tmp_path_factory):
    out = tmp_path_factory.mktemp("build") / "map"
    cfg = replace(CONFIG, lift=replace(CONFIG.lift, refine="none"))
    return out, build_map(demo, out, cfg, progress=False, names=NAMES)


def test_map_geometry_unrefined(built_unrefined, demo):
    """The paper's form (refine="none"): every Point3D is a cloud point, exactly, with the cloud's
    colour, and no point twice."""
    out, stats = built_unrefined
    cloud = demo.cloud.xyz
    pts = pycolmap.Reconstruction(str(out / "sfm")).points3D
    xyz = np.array([p.xyz for p in pts.values()])
    dist, src = cKDTree(cloud).query(xyz)
    assert (dist == 0).all()
    np.testing.assert_array_equal(cloud[src], xyz)
    np.testing.assert_array_equal(np.array([p.color for p in pts.values()]), demo.cloud.rgb[src])
    assert len(np.unique(src)) == len(src)
    assert stats["totals"]["points3D"] == len(pts)


def test_refined_points_lie_on_their_rays(built, built_unrefined, demo):
    """Default refine="plane": each Point3D is on (or within the 2 mm merge cell of) the ray of every
    keypoint that observes it, near a cloud point, with that point's colour; most of the demo's
    planar surfaces refine, and the refined map's points sit closer to the rays than cloud points."""
    cloud = demo.cloud.xyz
    spacing = built[1]["virtual_image"]["spacing"]
    off = {}
    for key, (out, _) in (("refined", built), ("cloud", built_unrefined)):
        m = load_map(out)
        pts = m.reconstruction.points3D
        if key == "refined":
            xyz = np.array([p.xyz for p in pts.values()])
            dist, src = cKDTree(cloud).query(xyz)
            assert dist.max() <= CONFIG.lift.refine_radius * spacing + 1e-9
            assert (dist > 1e-9).mean() > 0.8  # most moved off the cloud point onto the ray
            # The colour is that of a cloud point within the refinement radius (its source).
            colors = np.array([p.color for p in pts.values()])
            near = cKDTree(cloud).query_ball_point(xyz, CONFIG.lift.refine_radius * spacing + 1e-9)
            assert all((demo.cloud.rgb[n] == c).all(axis=1).any() for n, c in zip(near, colors))
        d = []
        for name in NAMES:
            ids = m.point3d_ids(name)
            hit = ids >= 0
            pc = m.pose(name).transform(m.points_xyz(ids[hit]))
            ray = m.camera(name).unproject(m.keypoints[name][hit])
            ray /= np.linalg.norm(ray, axis=1, keepdims=True)
            d.append(np.linalg.norm(pc - (pc * ray).sum(1, keepdims=True) * ray, axis=1))
        off[key] = np.concatenate(d)
    assert np.median(off["refined"]) < 1e-6 and np.percentile(off["refined"], 90) < 0.002
    assert np.median(off["cloud"]) > 0.002


def test_map_geometry(built, demo):
    out, stats = built
    m = load_map(out)
    assert m.names == NAMES
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    pts = rec.points3D

    # The taken pixel's centre is within max_px of the keypoint, or (where "median" moves off a
    # depth edge) within edge_radius_px of the keypoint's own pixel centre; the point lies within
    # its splat disc (at most max_splat_px) of the taken pixel's centre.
    h = np.sqrt(0.5)
    max_err = max(CONFIG.lift.max_px + h, CONFIG.lift.edge_radius_px + 2 * h) + CONFIG.virtual_image.max_splat_px
    name_of = {iid: im.name for iid, im in rec.images.items()}
    for name in NAMES:
        kp = m.keypoints[name]
        ids = m.point3d_ids(name)
        assert (ids >= 0).sum() == stats["images"][name]["lifted"]
        hit = ids >= 0
        uv, ok = m.camera(name).project(m.pose(name).transform(m.points_xyz(ids[hit])))
        assert ok.all()
        assert np.linalg.norm(uv - kp[hit], axis=1).max() <= max_err
        # Tracks list this keypoint.
        for k in np.flatnonzero(hit)[:20]:
            track = {(name_of[e.image_id], e.point2D_idx) for e in pts[int(ids[k])].track.elements}
            assert (name, int(k)) in track
    # Consecutive references overlap: some points are seen from several images.
    multi = [p for p in pts.values() if len({e.image_id for e in p.track.elements}) > 1]
    assert len(multi) > 10


def test_features_file(built):
    out, _ = built
    f = read_features_h5(out / "features.h5")
    assert set(f) == set(NAMES)
    for feats in f.values():
        assert feats.keypoints.dtype == np.float32 and feats.descriptors.shape[1] == 128


def test_process_reference_image_is_picklable(demo):
    view = demo.reference(NAMES[0])
    cfg = replace(CONFIG, features=FeatureConfig(max_keypoints=50))
    args = pickle.loads(pickle.dumps((view, demo.cloud.xyz[:1000], cfg)))
    r = process_reference_image(*args, with_ground_truth=False)
    back = pickle.loads(pickle.dumps(r))
    np.testing.assert_array_equal(back.point_idx, r.point_idx)
    assert back.vis_counts is None and back.lift_errors is None
    assert len(back.features) == len(r.point_idx) <= 50


def test_compact_points():
    used, pok = compact_points({"a": np.array([5, -1, 9, 5]), "b": np.array([9, 2]), "c": np.zeros(0, np.int64)})
    np.testing.assert_array_equal(used, [2, 5, 9])
    np.testing.assert_array_equal(pok["a"], [1, -1, 2, 1])
    np.testing.assert_array_equal(pok["b"], [2, 0])
    assert pok["c"].shape == (0,)


def test_lift_error_summary():
    s = lift_error_summary(np.array([0.005, 0.02, 0.05, 0.2]))
    assert s["count"] == 4 and s["median"] == pytest.approx(0.035)
    assert s["frac_below_0.01"] == 0.25 and s["frac_below_0.03"] == 0.5 and s["frac_below_0.10"] == 0.75
    assert lift_error_summary(np.zeros(0))["median"] is None


def test_bad_names_and_existing_output(demo, tmp_path):
    with pytest.raises(LimlocError, match="no reference image named"):
        build_map(demo, tmp_path / "m", CONFIG, progress=False, names=["nope.jpg"])
    (tmp_path / "exists").mkdir()
    (tmp_path / "exists" / "keep").write_text("x")
    with pytest.raises(LimlocError, match="exists"):
        build_map(demo, tmp_path / "exists", CONFIG, progress=False, names=NAMES[:1])
    assert (tmp_path / "exists" / "keep").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists"]


def test_cli(demo_dataset, tmp_path, capsys):
    ds = small_dataset(demo_dataset, tmp_path / "ds", NAMES[:1], with_depth=False)
    out = tmp_path / "map"
    argv = ["build-map", str(ds), str(out), "--max-keypoints", "100", "--max-px", "4",
            "--visibility", "zbuffer", "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "lifted" in printed and "points3D" in printed and "visibility" not in printed
    stats = json.loads((out / "stats.json").read_text())
    assert "visibility" not in stats and "lift_error_m" not in stats
    assert stats["config"]["visibility"]["mode"] == "zbuffer"
    assert stats["config"]["features"]["max_keypoints"] == 100
    assert stats["totals"]["images"] == 1
    assert stats["config"]["virtual_image"]["splat"] is True
    load_map(out)
    assert main(argv) == 2  # exists
    assert "exists" in capsys.readouterr().err
    assert main(argv + ["--overwrite", "--s-min", "2", "--s-max", "1"]) == 2  # bad shell
    assert main(argv + ["--overwrite"]) == 0
    assert main(argv + ["--overwrite", "--no-splat"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["config"]["virtual_image"]["splat"] is False and stats["virtual_image"]["spacing"] is None
    assert main(argv + ["--overwrite", "--splat-scale", "2", "--spacing", "0.02"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    vi = stats["config"]["virtual_image"]
    assert vi["splat_scale"] == 2 and vi["spacing"] == 0.02 and stats["virtual_image"]["spacing_estimated"] is False
    assert main(argv + ["--overwrite", "--splat-scale", "0"]) == 2


def test_cli_defaults_come_from_configs():
    from limloc.cli import build_parser
    from limloc.commands.build_map import config_from_args

    args = build_parser().parse_args(["build-map", "d", "o"])
    assert config_from_args(args) == BuildConfig()


def test_merge_points():
    """Keypoints that took one cloud point share a Point3D only where their refined points agree."""
    from limloc.build import ImageResult, merge_points

    cloud = np.array([[0.0, 0, 2], [1.0, 0, 2], [2.0, 0, 2]])

    def res(name, idx, xyz):
        idx = np.asarray(idx, np.int64)
        return ImageResult(name, None, idx, np.zeros(len(idx), np.uint8), 0, 0, 0.0,
                           xyz=None if xyz is None else np.asarray(xyz, float))

    nan = [np.nan] * 3
    a = res("a", [0, 1, -1], [[0.0101, 0, 2], [1.0, 0.0001, 2], nan])
    b = res("b", [0, 1], [[0.0102, 0, 2], [1.01, 0, 2]])  # same physical point as a's first; not its second
    xyz, src, pok = merge_points([a, b], cloud, tol=0.002)
    assert len(xyz) == 3 and sorted(src.tolist()) == [0, 1, 1]
    assert pok["a"][0] == pok["b"][0] and pok["a"][1] != pok["b"][1] and pok["a"][2] == -1
    np.testing.assert_allclose(xyz[pok["a"][0]], [0.01015, 0, 2])
    np.testing.assert_allclose(xyz[pok["b"][1]], [1.01, 0, 2])
    # Numbered by first keypoint (a's, then b's), not by cloud index.
    assert pok["a"][:2].tolist() == [0, 1] and pok["b"].tolist() == [0, 2] and src.tolist() == [0, 1, 1]
    # Unrefined results: Point3Ds are the cloud points, as compact_points gives them, in the
    # order of their first keypoint.
    xyz, src, pok = merge_points([res("a", [2, -1, 0], None), res("b", [1, 2], None)], cloud)
    np.testing.assert_array_equal(src, [2, 0, 1])
    np.testing.assert_array_equal(xyz, cloud[[2, 0, 1]])
    assert pok["a"].tolist() == [0, -1, 1] and pok["b"].tolist() == [2, 0]
