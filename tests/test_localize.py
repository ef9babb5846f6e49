import json

import numpy as np
import pytest

from limloc.camera import Camera, Pose, pose_error
from limloc.errors import LimlocError
from limloc.features import FeatureConfig, extract_features
from limloc.localize import (
    FAIL_FEW_MATCHES,
    FAIL_NO_RETRIEVAL,
    FAIL_PNP,
    LocalizationMap,
    LocalizeConfig,
    Localizer,
    estimate_pose,
    read_results,
    write_results,
)
from limloc.retrieval import RetrievalConfig
from limloc.synthetic import cast, look_at, make_room_scene, render


def random_pose(rng):
    ax = rng.normal(size=3)
    ax *= rng.uniform(0.1, 0.5) / np.linalg.norm(ax)
    import cv2

    R, _ = cv2.Rodrigues(ax)
    return Pose(R, rng.normal(size=3))


def correspondences(camera, pose, n, rng):
    """n world points in front of the camera and their exact pixels (centres at integers)."""
    uv = np.stack([rng.uniform(0, camera.width - 1, n), rng.uniform(0, camera.height - 1, n)], axis=1)
    depth = rng.uniform(1.5, 6.0, n)
    pc = camera.unproject(uv) * depth[:, None]
    return uv, pose.inverse().transform(pc)


@pytest.mark.parametrize("camera", [
    Camera("PINHOLE", 640, 480, (525.0, 520.0, 320.0, 240.0)),
    Camera("SIMPLE_RADIAL", 800, 600, (600.0, 401.0, 299.0, -0.05)),
])
def test_pnp_recovers_pose_sub_mm(camera):
    rng = np.random.default_rng(0)
    pose = random_pose(rng)
    uv, xyz = correspondences(camera, pose, 200, rng)
    # A fifth of outliers: RANSAC must reject them.
    bad = rng.choice(200, 40, replace=False)
    uv[bad] = rng.uniform(0, 480, (40, 2))
    est = estimate_pose(uv, xyz, camera, LocalizeConfig(ransac_max_error_px=4.0))
    assert est.success and est.reason is None
    dt, dr = pose_error(est.pose, pose)
    assert dt < 1e-4 and dr < 1e-3
    assert not est.inliers[bad].any() and est.num_inliers == 160


def test_pnp_half_pixel_matters():
    """Without the +0.5 hand-over the same data gives a rotation off by ~0.08 degrees."""
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    rng = np.random.default_rng(1)
    pose = random_pose(rng)
    uv, xyz = correspondences(camera, pose, 100, rng)
    good = estimate_pose(uv, xyz, camera)
    shifted = estimate_pose(uv - 0.5, xyz, camera)
    assert pose_error(good.pose, pose)[1] < 1e-3
    assert pose_error(shifted.pose, pose)[1] > 0.05


def test_failures_have_reasons_and_no_pose():
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    rng = np.random.default_rng(2)
    pose = random_pose(rng)
    uv, xyz = correspondences(camera, pose, 5, rng)
    est = estimate_pose(uv, xyz, camera)
    assert est.pose is None and est.reason.startswith(FAIL_FEW_MATCHES)
    # Pure noise: no consistent pose with enough inliers.
    uv = rng.uniform(0, 480, (60, 2))
    xyz = rng.normal(size=(60, 3)) + [0, 0, 5]
    est = estimate_pose(uv, xyz, camera, LocalizeConfig(ransac_max_error_px=1.0, min_inliers=20))
    assert est.pose is None and est.reason.startswith(FAIL_PNP)
    with pytest.raises(LimlocError):
        estimate_pose(uv, xyz[:10], camera)
    with pytest.raises(LimlocError):
        LocalizeConfig(retrieval="netvlad")


def test_results_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    poses = {f"seq/{i:03d}.png": random_pose(rng) for i in range(5)}
    path = write_results(tmp_path / "results.txt", poses)
    lines = path.read_text().splitlines()
    assert len(lines) == 5 and len(lines[0].split()) == 8
    name, *vals = lines[0].split()
    q = np.array(vals[:4], float)
    np.testing.assert_allclose(q, poses[name].qvec_wxyz(), atol=1e-12)  # w first
    np.testing.assert_allclose(np.array(vals[4:], float), poses[name].t, atol=1e-12)
    back = read_results(path)
    assert set(back) == set(poses)
    for n in poses:
        np.testing.assert_allclose(back[n].R, poses[n].R, atol=1e-12)
        np.testing.assert_allclose(back[n].t, poses[n].t, atol=1e-12)
    (tmp_path / "bad.txt").write_text("a 1 0 0\n")
    with pytest.raises(LimlocError, match="bad.txt:1"):
        read_results(tmp_path / "bad.txt")
    with pytest.raises(LimlocError, match="whitespace"):
        write_results(tmp_path / "x.txt", {"a b": poses["seq/000.png"]})


# ---------------------------------------------------------------------------- on a rendered scene

CAM = Camera("PINHOLE", 320, 240, (250.0, 250.0, 160.0, 120.0))


def exact_lift(scene, camera, pose, keypoints):
    """(N,3) world points hit by the rays through the keypoints, NaN on a miss."""
    dirs = camera.unproject(keypoints.astype(np.float64)) @ pose.R
    t, prim = cast(scene, pose.center, dirs)
    xyz = pose.center + t[:, None] * dirs
    xyz[prim < 0] = np.nan
    return xyz


def rendered_map(scene, ref_poses, cfg=FeatureConfig(max_keypoints=1500)):
    names = tuple(f"ref_{i}.png" for i in range(len(ref_poses)))
    feats, rows, xyz = {}, {}, []
    count = 0
    for n, p in zip(names, ref_poses):
        f = extract_features(render(scene, CAM, p, supersample=1).image, cfg)
        pts = exact_lift(scene, CAM, p, f.keypoints)
        ok = np.isfinite(pts).all(axis=1)
        r = np.full(len(f), -1, np.int64)
        r[ok] = count + np.arange(ok.sum())
        count += int(ok.sum())
        feats[n], rows[n] = f, r
        xyz.append(pts[ok])
    return LocalizationMap(names, feats, rows, np.concatenate(xyz), {n: CAM for n in names},
                           dict(zip(names, ref_poses)))


@pytest.fixture(scope="module")
def scene_map():
    scene = make_room_scene(seed=3)
    refs = [look_at([1.2, 1.0 + 0.25 * i, 1.5], [3.0, 2.0 + 0.3 * i, 1.0]) for i in range(4)]
    refs += [look_at([4.5, 3.0, 1.4], [5.0, 0.5, 0.8])]
    return scene, rendered_map(scene, refs)


def test_localizer_on_rendered_scene(scene_map, tmp_path):
    scene, lmap = scene_map
    gt = look_at([1.25, 1.4, 1.45], [3.0, 2.5, 1.05])
    img = render(scene, CAM, gt, supersample=1).image
    loc = Localizer(lmap, LocalizeConfig(top_k=3, retrieval_config=RetrievalConfig(num_words=16)))
    res, feats = loc.localize_image("q.png", img, CAM)
    assert res.success, res.reason
    dt, dr = pose_error(res.pose, gt)
    assert dt < 0.005 and dr < 0.2
    assert "ref_4.png" not in [n for n, _ in res.retrieved[:2]]  # faces elsewhere
    assert res.inliers >= 50 and res.correspondences >= res.inliers
    assert set(res.timings) == {"extract", "retrieval", "matching", "pnp"}
    json.dumps(res.to_json())

    # Pose retrieval needs a prior; with it the nearest references are matched.
    ploc = Localizer(lmap, LocalizeConfig(retrieval="poses", top_k=2))
    with pytest.raises(LimlocError, match="prior"):
        ploc.localize_features("q.png", feats, CAM)
    pres = ploc.localize_features("q.png", feats, CAM, prior=gt)
    assert pres.success and pose_error(pres.pose, gt)[0] < 0.005
    # A prior facing where no reference looks gives no candidates: a failure, not a guess.
    away = look_at([1.25, 1.4, 1.45], [-3.0, 1.4, 1.45])
    none = ploc.localize_features("q.png", feats, CAM, prior=away)
    assert none.pose is None and none.reason == FAIL_NO_RETRIEVAL

    # A map without 3D points gives too few 2D-3D matches.
    empty = LocalizationMap(lmap.names, lmap.features, {n: np.full_like(r, -1) for n, r in lmap.point_rows.items()},
                            np.zeros((0, 3)), lmap.cameras, lmap.poses)
    eres = Localizer(empty, LocalizeConfig(retrieval="poses")).localize_features("q.png", feats, CAM, prior=gt)
    assert eres.pose is None and eres.reason.startswith(FAIL_FEW_MATCHES) and eres.correspondences == 0


def test_match_first_matches_the_rest_only_when_the_first_pose_is_not_confident(scene_map):
    """match_first: a confident first pose from the best-ranked references leaves the others unmatched
    (bar the nearest references of the second pose); an unconfident one matches every retrieved one."""
    from dataclasses import replace

    scene, lmap = scene_map
    gt = look_at([1.25, 1.4, 1.45], [3.0, 2.5, 1.05])
    feats = extract_features(render(scene, CAM, gt, supersample=1).image, FeatureConfig(max_keypoints=1500))
    base = LocalizeConfig(top_k=5, nearest_refs=2, retrieval_config=RetrievalConfig(num_words=16))
    every = Localizer(lmap, base).localize_features("q.png", feats, CAM)
    assert every.success and set(every.matches) == {n for n, _ in every.retrieved}  # nn: all at once
    assert Localizer(lmap, base).config.match_first == 0

    first = Localizer(lmap, replace(base, match_first=1, confident_inliers=10)).localize_features("q.png", feats, CAM)
    assert first.success and pose_error(first.pose, gt)[0] < 0.005
    retrieved = [n for n, _ in first.retrieved]
    near = list(first.pose_references)
    assert len(near) == 2 and set(near) <= set(retrieved)
    # The best-ranked reference and the two nearest to the first pose, nothing else.
    assert set(first.matches) == {retrieved[0], *near} and len(first.matches) < len(retrieved)
    for n in first.matches:  # the same pairs as when all are matched
        assert first.matches[n] == every.matches[n]

    # Not confident: every retrieved reference is matched, and the pose is the all-at-once one.
    unsure = Localizer(lmap, replace(base, match_first=1, confident_inliers=10**6)).localize_features("q.png", feats, CAM)
    assert set(unsure.matches) == set(retrieved)
    assert unsure.pose_references == every.pose_references
    assert np.allclose(unsure.pose.matrix(), every.pose.matrix())

    with pytest.raises(LimlocError, match="match_first"):
        LocalizeConfig(match_first=-1)
    with pytest.raises(LimlocError, match="confident_inliers"):
        LocalizeConfig(confident_inliers=1.5)


def test_query_keypoint_limit_resolves_against_the_map_features():
    """query_max_keypoints: None caps the map's max_keypoints per feature type (QUERY_MAX_KEYPOINTS),
    0 keeps the map's, a number is the query's; a resolved config resolves to itself."""
    from dataclasses import replace

    from limloc.localize import QUERY_MAX_KEYPOINTS, query_feature_config

    sift, xfeat = FeatureConfig(max_keypoints=3000), FeatureConfig(name="xfeat", max_keypoints=2048)
    cap = QUERY_MAX_KEYPOINTS["xfeat"]
    assert "sift" not in QUERY_MAX_KEYPOINTS and cap < 2048
    assert query_feature_config(LocalizeConfig(), sift) == sift
    assert query_feature_config(LocalizeConfig(), xfeat) == replace(xfeat, max_keypoints=cap)
    assert query_feature_config(LocalizeConfig(), replace(xfeat, max_keypoints=cap // 2)).max_keypoints == cap // 2
    assert query_feature_config(LocalizeConfig(query_max_keypoints=0), xfeat) == xfeat
    assert query_feature_config(LocalizeConfig(query_max_keypoints=500), sift) == replace(sift, max_keypoints=500)
    assert query_feature_config(LocalizeConfig(features=xfeat, query_max_keypoints=4096)).max_keypoints == 4096
    assert query_feature_config(LocalizeConfig()) == FeatureConfig()  # no map settings: SIFT's defaults
    for q in (None, 0, 700):  # idempotent: the resolved features resolve to themselves
        first = query_feature_config(LocalizeConfig(query_max_keypoints=q), xfeat)
        assert query_feature_config(LocalizeConfig(features=first, query_max_keypoints=q)) == first
    for bad in (-1, 1.5, True):
        with pytest.raises(LimlocError, match="query_max_keypoints"):
            LocalizeConfig(query_max_keypoints=bad)


def test_localizer_extracts_the_query_keypoint_limit(scene_map):
    """A query limited to a few hundred keypoints extracts that many (the strongest of the map's
    extraction), matches no more than it has, and still localizes; the resolved config records it."""
    from dataclasses import replace

    scene, lmap = scene_map
    lmap = replace(lmap, feature_config=FeatureConfig(max_keypoints=1500))
    gt = look_at([1.25, 1.4, 1.45], [3.0, 2.5, 1.05])
    img = render(scene, CAM, gt, supersample=1).image
    base = LocalizeConfig(top_k=3, retrieval_config=RetrievalConfig(num_words=16))
    full_loc, small_loc = Localizer(lmap, base), Localizer(lmap, replace(base, query_max_keypoints=300))
    assert full_loc.config.query_max_keypoints == 1500 and small_loc.config.query_max_keypoints == 300
    assert small_loc.config.features == replace(lmap.feature_config, max_keypoints=300)
    assert Localizer(lmap, small_loc.config).config == small_loc.config
    full, full_feats = full_loc.localize_image("q.png", img, CAM)
    small, small_feats = small_loc.localize_image("q.png", img, CAM)
    assert len(full_feats) > 300 == len(small_feats)
    # The strongest 300 of the full extraction.
    np.testing.assert_array_equal(small_feats.keypoints, full_feats.keypoints[:300])
    assert max(full.matches.values()) > 300 >= max(small.matches.values())
    assert small.success and pose_error(small.pose, gt)[0] < 0.01


def test_map_round_trip_and_hloc_export(scene_map, tmp_path):
    """Written with mapio, loaded back, localized; hloc's input files have hloc's layout."""
    import h5py

    from limloc.dataset import View
    from limloc.localize import export_hloc
    from limloc.mapio import load_map, write_reference_map

    scene, lmap = scene_map
    views = [View(n, None, lmap.cameras[n], lmap.poses[n]) for n in lmap.names]
    write_reference_map(tmp_path / "map", views, lmap.features, lmap.xyz, lmap.point_rows)
    back = LocalizationMap.from_reference_map(load_map(tmp_path / "map"))
    assert back.names == lmap.names
    for n in lmap.names:
        np.testing.assert_array_equal(back.point_rows[n] >= 0, lmap.point_rows[n] >= 0)
        sel = lmap.point_rows[n] >= 0
        np.testing.assert_allclose(back.xyz[back.point_rows[n][sel]], lmap.xyz[lmap.point_rows[n][sel]])

    gt = look_at([1.25, 1.4, 1.45], [3.0, 2.5, 1.05])
    loc = Localizer(back, LocalizeConfig(retrieval="poses", top_k=2))
    qf = extract_features(render(scene, CAM, gt, supersample=1).image, FeatureConfig(max_keypoints=1500))
    res = loc.localize_features("query/q_1.png", qf, CAM, prior=gt)
    assert res.success and pose_error(res.pose, gt)[0] < 0.005
    qname = res.name
    out = export_hloc(tmp_path / "hloc", tmp_path / "map", back, {qname: qf}, {qname: CAM}, [res], loc.config.matcher)

    with h5py.File(out / "features.h5", "r") as f:
        g = f[qname]  # '/' in the name nests groups, as in hloc
        assert g["keypoints"].shape == (len(qf), 2) and g["keypoints"].dtype == np.float32
        assert g["descriptors"].shape == (128, len(qf))
        assert set(lmap.names) <= set(f.keys())
    pairs = (out / "pairs-query.txt").read_text().splitlines()
    assert pairs == [f"{qname} {r}" for r, _ in res.retrieved]
    with h5py.File(out / "matches.h5", "r") as f:
        for line in pairs:
            a, b = line.split()
            g = f[a.replace("/", "-")][b.replace("/", "-")]
            m0 = g["matches0"][()]
            assert m0.shape == (len(qf),) and m0.dtype == np.int16
            assert m0.max() < len(back.features[b]) and (m0 >= -1).all()
            assert g["matching_scores0"].shape == (len(qf),)
    name, model, w, h, *params = (out / "queries_with_intrinsics.txt").read_text().split()
    assert (name, model, int(w), int(h)) == (qname, "PINHOLE", 320, 240)
    np.testing.assert_allclose(np.array(params, float), CAM.params)
    assert (out / "sfm" / "images.bin").is_file()


def test_nearest_references_prefer_close_cameras_facing_the_same_way():
    from limloc.localize import nearest_references

    query = look_at((0.0, 0.0, 1.5), (3.0, 0.0, 1.5))  # looking along +x
    poses = {
        "near_back": look_at((0.1, 0.0, 1.5), (-3.0, 0.0, 1.5)),   # closest, but facing away
        "near": look_at((0.3, 0.1, 1.5), (3.0, 0.5, 1.5)),
        "mid": look_at((0.8, 0.0, 1.5), (3.0, 0.0, 1.5)),
        "far": look_at((3.0, 2.0, 1.5), (6.0, 2.0, 1.5)),
    }
    names = list(poses)
    assert nearest_references(query, names, poses, 2) == ["near", "mid"]
    assert nearest_references(query, names, poses, 4) == ["near", "mid", "far", "near_back"]
    with pytest.raises(LimlocError, match="nearest_refs"):
        LocalizeConfig(nearest_refs=-1)
    with pytest.raises(LimlocError, match="nearest_refs"):
        LocalizeConfig(nearest_refs=1.5)
