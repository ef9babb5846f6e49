import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.cli import main as cli_main
from limloc.dataset import View, load_dataset
from limloc.errors import LimlocError
from limloc.evaluate import (
    THRESHOLDS,
    EvalConfig,
    drop_keypoints,
    format_markdown,
    keypoint_3d_errors,
    pose_errors,
    recall,
    run_evaluation,
    shift_points,
)
from limloc.features import FeatureConfig, Features
from limloc.localize import LocalizationMap, read_results
from limloc.synthetic import look_at

CAM = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))


def test_pose_errors_and_recall():
    gt = {f"q{i}": look_at([i, 0, 1.0], [i, 5, 1.0]) for i in range(4)}
    est = {
        "q0": gt["q0"],
        "q1": Pose(gt["q1"].R, gt["q1"].t + [0.02, 0, 0]),  # 2 cm off
        "q2": look_at([2.3, 0, 1.0], [2.3, 5, 1.2]),  # 30 cm, ~2.3 deg
    }
    t, r = pose_errors(est, gt)
    np.testing.assert_allclose(t[:3], [0, 0.02, 0.3], atol=1e-9)
    assert np.isinf(t[3]) and np.isinf(r[3])
    rc = recall(t, r)
    assert list(rc) == [k for k, _, _ in THRESHOLDS]
    assert rc["1cm_1deg"] == 25.0 and rc["3cm_1deg"] == 50.0 and rc["1m_10deg"] == 75.0


def tiny_map(n_images=3, n_kp=100, n_pts=250, seed=0):
    rng = np.random.default_rng(seed)
    names = tuple(f"r{i}" for i in range(n_images))
    feats = {n: Features(rng.uniform(0, 40, (n_kp, 2)), rng.random((n_kp, 8)), np.ones(n_kp), (64, 48))
             for n in names}
    rows = {n: np.where(rng.random(n_kp) < 0.7, rng.integers(0, n_pts, n_kp), -1) for n in names}
    return LocalizationMap(names, feats, rows, rng.normal(size=(n_pts, 3)), {n: CAM for n in names},
                           {n: Pose.identity() for n in names})


def test_drop_keypoints_evenly_per_image():
    lmap = tiny_map()
    for f in (0.2, 0.5, 0.8):
        d = drop_keypoints(lmap, f, seed=1)
        for n in lmap.names:
            before = lmap.point_rows[n] >= 0
            after = d.point_rows[n] >= 0
            assert after.sum() == before.sum() - round(f * before.sum())
            assert not (after & ~before).any()  # nothing is added
            np.testing.assert_array_equal(d.point_rows[n][after], lmap.point_rows[n][after])
    assert (lmap.point_rows["r0"] >= 0).sum() > 50  # the original is untouched


def test_shift_points_a_third_per_axis():
    lmap = tiny_map(n_pts=300)
    s = shift_points(lmap, 0.1, seed=2)
    delta = s.xyz - lmap.xyz
    moved = np.abs(delta) > 1e-12
    assert (moved.sum(axis=1) == 1).all()
    np.testing.assert_allclose(np.abs(delta[moved]), 0.1)
    np.testing.assert_array_equal(moved.sum(axis=0), [100, 100, 100])
    assert abs(delta.sum(axis=0)).max() < 0.1 * 40  # signs balance out roughly


def test_keypoint_3d_errors_against_depth(tmp_path):
    from limloc.dataset import DatasetWriter

    pose = look_at([0, 0, 0], [0, 0, 1], up=(0, -1, 0))
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, :10] = 0  # no measurement there
    w = DatasetWriter(tmp_path / "d")
    w.write_depth("reference", "r0", depth)
    dpath = w.depth_path("reference", "r0")
    kp = np.array([[20.0, 10.0], [30.2, 40.0], [5.0, 5.0]], np.float32)
    truth = pose.inverse().transform(CAM.unproject(kp) * 2.0)
    xyz = truth + [[0, 0, 0.05], [0.0, 0.0, 0.0], [0, 0, 0]]
    lmap = LocalizationMap(("r0",), {"r0": Features(kp, np.zeros((3, 4)), np.ones(3), (64, 48))},
                           {"r0": np.array([0, 1, 2])}, xyz, {"r0": CAM}, {"r0": pose})
    e = keypoint_3d_errors(lmap, [View("r0", None, CAM, pose, dpath)])
    # The third keypoint has no depth; the second sits 0.2 px off its pixel centre (same depth).
    np.testing.assert_allclose(e, [0.05, 0.0], atol=1e-6)
    w.abort()


def test_config_and_input_errors(tmp_path):
    with pytest.raises(LimlocError):
        EvalConfig(drop_fractions=(1.0,))
    with pytest.raises(LimlocError):
        EvalConfig(max_queries=0)
    with pytest.raises(LimlocError, match="unknown methods"):
        run_evaluation(tmp_path, tmp_path / "o", methods=["netvlad"])


# ---------------------------------------------------------------------------- demo scene, end to end


@pytest.fixture(scope="module")
def demo_eval(demo_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "out"
    # Fewer keypoints than the default keep this test to a minute or so on two cores.
    cfg = EvalConfig(features=FeatureConfig(max_keypoints=1500), max_queries=5)
    res = run_evaluation(demo_dataset, out, methods=["limloc", "image-only", "image-only-colmap", "image-only-dlt"],
                         config=cfg)
    return out, res


def test_evaluation_end_to_end_on_demo_scene(demo_eval, demo_dataset):
    out, res = demo_eval
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(res))
    assert res["queries"] == 5 and set(res["methods"]) == {"limloc", "image-only", "image-only-colmap", "image-only-dlt"}
    for m, e in res["methods"].items():
        assert set(e["recall"]) == {k for k, _, _ in THRESHOLDS}
        for k in ("features", "median_t_m", "median_r_deg", "localized", "reference_images", "lift_ratio",
                  "map_seconds", "build_seconds", "query_seconds_median", "retrieval_recall", "keypoint_error"):
            assert k in e, k
        assert e["features"] == "sift" and e["reference_images"] == 26
        assert e["localized"] == 5 and e["recall"]["5cm_5deg"] == 100.0
        assert e["median_t_m"] < 0.01 and e["retrieval_recall"] == 100.0
        # Every localized query is in the hloc results file, and errors agree.
        poses = read_results(out / "runs" / m / "results.txt")
        assert len(poses) == 5
    lim, img = res["methods"]["limloc"], res["methods"]["image-only"]
    # The LiDAR map lifts (nearly) every keypoint; triangulation only the matched, verified ones.
    assert lim["lift_ratio"] > 0.9 > img["lift_ratio"] and lim["points3d"] > img["points3d"]
    assert lim["keypoint_error"]["count"] > 0 and img["keypoint_error"]["count"] > 0
    for f in ("results.md", "recall.png", "error_cdf.png", "keypoint_error_cdf.png"):
        assert (out / f).stat().st_size > 0
    md = (out / "results.md").read_text()
    assert "| limloc (sift) |" in md and "0.01m/1°" in md and "2D→3D ratio" in md


def test_both_image_only_maps_in_one_table(demo_eval):
    """image-only takes the default triangulator; the explicit methods name theirs; results.md names the stronger."""
    from limloc.baseline import BaselineConfig
    from limloc.evaluate import image_only_strength

    out, res = demo_eval
    m = res["methods"]
    assert m["image-only"]["triangulator"] == BaselineConfig().triangulator
    assert m["image-only-colmap"]["triangulator"] == "colmap" and m["image-only-dlt"]["triangulator"] == "dlt"
    default = m[f"image-only-{BaselineConfig().triangulator}"]
    assert m["image-only"]["points3d"] == default["points3d"]  # the same map, built twice
    stats = json.loads((Path(m["image-only-colmap"]["map_dir"]) / "stats.json").read_text())
    assert stats["triangulator"] == "colmap" and stats["points"] == m["image-only-colmap"]["points3d"]
    assert (Path(m["image-only-colmap"]["map_dir"]) / "database.db").is_file()
    best = max(("image-only-colmap", "image-only-dlt"), key=lambda k: image_only_strength(m[k]))
    md = (out / "results.md").read_text()
    assert f"{best} ({m[best]['triangulator']}) is the stronger image-only map for sift" in md
    assert "| image-only-colmap (sift) |" in md and "| image-only-dlt (sift) |" in md


def test_limloc_beats_image_only_on_demo(demo_eval):
    """On exact geometry the LiDAR map is the more accurate one: its keypoints' 3D points (refined
    onto their rays) are closer to the truth than triangulated ones, more keypoints have one, and
    the queries localize more precisely."""
    _, res = demo_eval
    lim = res["methods"]["limloc"]
    for key in ("image-only-colmap", "image-only-dlt"):
        img = res["methods"][key]
        assert lim["keypoint_error"]["median_m"] < 0.5 * img["keypoint_error"]["median_m"], key
        assert lim["keypoint_error"]["pct_below"]["1cm"] > img["keypoint_error"]["pct_below"]["1cm"], key
        assert lim["lift_ratio"] > img["lift_ratio"] + 0.2, key
        assert lim["median_t_m"] < img["median_t_m"] and lim["median_r_deg"] <= img["median_r_deg"], key


def test_localize_cli_on_demo_map(demo_eval, demo_dataset, tmp_path):
    out, res = demo_eval
    map_dir = res["methods"]["limloc"]["map_dir"]
    rc = cli_main(["localize", map_dir, str(demo_dataset), str(tmp_path / "loc"), "--max-queries", "2",
                   "--top-k", "3", "--export-hloc", str(tmp_path / "hloc")])
    assert rc == 0
    log = json.loads((tmp_path / "loc" / "log.json").read_text())
    assert log["queries"] == 2 and log["localized"] == 2
    assert all(len(q["retrieved"]) == 3 and q["localized"] for q in log["per_query"])
    poses = read_results(tmp_path / "loc" / "results.txt")
    gt = {q.name: q.pose for q in load_dataset(demo_dataset).queries}
    t, _ = pose_errors(poses, {n: gt[n] for n in poses})
    assert (t < 0.02).all()
    assert len((tmp_path / "hloc" / "pairs-query.txt").read_text().splitlines()) == 6
    for f in ("features.h5", "matches.h5", "queries_with_intrinsics.txt", "sfm/points3D.bin"):
        assert (tmp_path / "hloc" / f).is_file()
    assert log["match_first"] == 0 and log["match_precision"] is None  # sift: nn, every retrieved pair
    map_kp = json.loads((Path(map_dir) / "stats.json").read_text())["config"]["features"]["max_keypoints"]
    assert log["query_max_keypoints"] == map_kp  # sift: the map's extraction
    with h5py.File(tmp_path / "hloc" / "features.h5", "r") as f:
        assert max(len(f[q["name"]]["keypoints"]) for q in log["per_query"]) > 200
    # --match-first: the best-ranked reference first; its pose is confident, so at most the nearest
    # references of the second pose are matched besides it.
    rc = cli_main(["localize", map_dir, str(demo_dataset), str(tmp_path / "loc1"), "--max-queries", "2",
                   "--top-k", "5", "--nearest-refs", "1", "--match-first", "1", "--quiet"])
    assert rc == 0
    log1 = json.loads((tmp_path / "loc1" / "log.json").read_text())
    assert log1["match_first"] == 1 and log1["localized"] == 2
    assert all(len(q["matches"]) <= 2 < len(q["retrieved"]) for q in log1["per_query"])
    # --query-max-keypoints: the queries' strongest 200, no pair matching more.
    rc = cli_main(["localize", map_dir, str(demo_dataset), str(tmp_path / "loc2"), "--max-queries", "2",
                   "--query-max-keypoints", "200", "--export-hloc", str(tmp_path / "hloc2"), "--quiet"])
    assert rc == 0
    log2 = json.loads((tmp_path / "loc2" / "log.json").read_text())
    assert log2["query_max_keypoints"] == 200 and log2["localized"] == 2
    assert all(max(q["matches"].values()) <= 200 for q in log2["per_query"])
    with h5py.File(tmp_path / "hloc2" / "features.h5", "r") as f:
        assert all(len(f[q["name"]]["keypoints"]) == 200 for q in log2["per_query"])
    # Bad input: a CLI error, exit code 2.
    assert cli_main(["localize", str(tmp_path / "nomap"), str(demo_dataset), str(tmp_path / "x")]) == 2
    assert cli_main(["localize", map_dir, str(demo_dataset), str(tmp_path / "x"), "--match-first", "-1"]) == 2
    assert cli_main(["localize", map_dir, str(demo_dataset), str(tmp_path / "x"), "--query-max-keypoints", "-5"]) == 2
    assert not (tmp_path / "x").exists()


def test_evaluate_extracts_queries_at_the_query_keypoint_limit(demo_dataset, tmp_path):
    """evaluate --query-max-keypoints: the queries' features have that many keypoints (every pair
    matches at most that many), the map keeps its own, and results.json records both."""
    out = tmp_path / "ev"
    assert cli_main(["evaluate", str(demo_dataset), str(out), "--methods", "limloc", "--max-queries", "2",
                     "--reference-every", "6", "--max-keypoints", "800", "--query-max-keypoints", "150",
                     "--quiet"]) == 0
    e = json.loads((out / "results.json").read_text())["methods"]["limloc"]
    assert e["query_max_keypoints"] == 150 and e["keypoints_per_image"] > 150 and e["localized"] == 2
    per_query = json.loads((out / "runs" / "limloc" / "log.json").read_text())["per_query"]
    assert all(0 < max(q["matches"].values()) <= 150 for q in per_query)
    assert cli_main(["evaluate", str(demo_dataset), str(tmp_path / "x"), "--query-max-keypoints", "-1"]) == 2
    assert not (tmp_path / "x").exists()


def test_markdown_with_degrade_section():
    rec = {k: 50.0 for k, _, _ in THRESHOLDS}
    entry = {"features": "sift", "recall": rec, "median_t_m": 0.012, "median_r_deg": 0.3, "localized": 4,
             "reference_images": 3, "keypoints_per_image": 10.0, "lifted_per_image": 9.0, "lift_ratio": 0.9,
             "points3d": 20, "map_seconds": 1.0, "query_seconds_median": 0.2, "retrieval_recall": None}
    res = {"dataset": "x", "queries": 8, "methods": {"limloc": entry},
           "degrade": {"method": "limloc", "drop": {"20%": {"recall": rec}}, "shift": {"1cm": {"recall": rec}}}}
    md = format_markdown(res)
    assert "| -20% keypoints |" in md and "| +1cm shift |" in md and "| original |" in md
    assert "| 1.20 | 0.30 | 4/8 | - |" in md  # no inlier ratio recorded
    entry["inlier_ratio"] = 0.875
    assert "| 1.20 | 0.30 | 4/8 | 87.5 |" in format_markdown(res)


def test_inlier_ratio_is_the_median_over_localized_queries():
    from limloc.camera import Pose
    from limloc.evaluate import inlier_ratio
    from limloc.localize import QueryResult

    def res(pose, corr, inl):
        return QueryResult("q", pose, None if pose else "PnP failed", [], {}, corr, inl, 0.1)

    p = Pose(np.eye(3), np.zeros(3))
    assert inlier_ratio([res(p, 100, 90), res(p, 100, 50), res(p, 10, 10), res(None, 100, 0)]) == pytest.approx(0.9)
    assert inlier_ratio([res(None, 100, 3)]) is None


def test_rir_methods_on_demo(demo_dataset, tmp_path):
    """limloc-rir builds from the RIR-kept images, thin from as many evenly spaced ones."""
    from limloc.evaluate import EvalConfig, run_evaluation
    from limloc.features import FeatureConfig

    cfg = EvalConfig(max_queries=2, features=FeatureConfig(max_keypoints=1024))
    out = tmp_path / "ev"
    res = run_evaluation(demo_dataset, out, methods=["limloc-rir", "thin"], config=cfg)
    rir = json.loads((out / "rir.json").read_text())
    kept = rir["kept_count"]
    assert 0 < kept < rir["images"] == 26
    assert res["methods"]["limloc-rir"]["reference_images"] == kept == res["methods"]["thin"]["reference_images"]
    stats = json.loads((out / "maps" / "limloc-rir" / "stats.json").read_text())
    assert sorted(stats["images"]) == sorted(rir["kept"])
    md = (out / "results.md").read_text()
    assert "Reference Image Reduction kept" in md
    # limloc-rir's map time includes the reduction; thin's is its build alone.
    r, t = res["methods"]["limloc-rir"], res["methods"]["thin"]
    assert r["map_seconds"] == pytest.approx(r["build_seconds"] + res["rir"]["seconds"], abs=2e-3)
    assert t["map_seconds"] == t["build_seconds"]
    assert f"+ RIR {r['map_seconds'] - r['build_seconds']:.1f})" in md


def test_lightglue_settings_of_a_run_of_several_features_are_the_learned_ones(demo_dataset):
    from dataclasses import replace

    from limloc.evaluate import EvalConfig, check_matcher_settings, feature_eval_config, run_evaluation
    from limloc.localize import LocalizeConfig
    from limloc.matching import MatcherConfig

    config = EvalConfig(localize=LocalizeConfig(matcher=MatcherConfig(depth_confidence=0.95, width_confidence=-1.0)))
    xfeat = feature_eval_config(config, "xfeat")
    assert (xfeat.localize.matcher.depth_confidence, xfeat.localize.matcher.width_confidence) == (0.95, -1.0)
    assert xfeat.baseline.matcher == xfeat.localize.matcher  # the image-only map is matched alike
    sift = feature_eval_config(config, "sift")
    assert sift.localize.matcher == sift.baseline.matcher == MatcherConfig()
    # A matcher named outright keeps what it was given (nn with them is refused when resolved).
    named = replace(config, localize=replace(config.localize, matcher=MatcherConfig(name="nn", depth_confidence=0.95)))
    assert feature_eval_config(named, "sift").localize.matcher.depth_confidence == 0.95
    # A run of SIFT alone has no use for them: refused before any work, through the API as on the CLI.
    check_matcher_settings(config, ["sift", "xfeat"])
    with pytest.raises(LimlocError, match=r"depth_confidence \(--depth-confidence\) is a setting"):
        check_matcher_settings(config, ["sift"])
    with pytest.raises(LimlocError, match="is a setting of the learned matchers"):
        run_evaluation(demo_dataset, Path("/nonexistent/never-written"), ["limloc"], config, features=["sift"])
