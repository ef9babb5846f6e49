import numpy as np
import pytest

from limloc.baseline import (
    BaselineConfig,
    build_tracks,
    pairs_from_poses,
    triangulate_map,
    triangulate_tracks,
    verify_matches,
)
from limloc.camera import Camera
from limloc.dataset import View
from limloc.errors import LimlocError
from limloc.features import FeatureConfig, extract_features
from limloc.matching import Matches
from limloc.synthetic import cast, look_at, make_room_scene, render

CAM = Camera("PINHOLE", 320, 240, (250.0, 250.0, 160.0, 120.0))


def test_pairs_from_poses_respects_angle_and_cap():
    poses = [look_at([0.2 * i, 0, 1.5], [0.2 * i, 3, 1.5]) for i in range(5)]
    poses.append(look_at([0.1, 0, 1.5], [0.1, -3, 1.5]))  # near, but facing backwards
    pairs = pairs_from_poses(poses, k=2, max_angle_deg=30)
    assert (pairs[:, 0] < pairs[:, 1]).all()
    assert not (pairs == 5).any()
    assert {tuple(p) for p in pairs.tolist()} == {(0, 1), (0, 2), (1, 2), (2, 3), (2, 4), (3, 4)}
    assert len(pairs_from_poses(poses, k=4, max_angle_deg=30, max_distance_m=0.25)) == 4


def test_build_tracks_unions_and_drops_conflicts():
    # Image 0 kp 1 <-> image 1 kp 2 <-> image 2 kp 0: one track of three.
    # Image 0 kp 3 and kp 4 both reach image 1 kp 5: that image's keypoints conflict.
    pm = [
        (0, 1, np.array([[1, 2], [3, 5], [4, 5]])),
        (1, 2, np.array([[2, 0], [5, 7]])),
    ]
    t = build_tracks([6, 6, 8], pm)
    obs = {(i, k): tr for i, k, tr in zip(t.image.tolist(), t.keypoint.tolist(), t.track.tolist())}
    assert obs[(0, 1)] == obs[(1, 2)] == obs[(2, 0)]
    # The conflicted component keeps image 1 kp 5 and image 2 kp 7 only (image 0 had two).
    assert (0, 3) not in obs and (0, 4) not in obs
    assert obs[(1, 5)] == obs[(2, 7)] != obs[(0, 1)]
    assert t.num_tracks == 2
    assert (np.diff(t.track) >= 0).all()


def views_and_points(rng, n_views=4, n_points=300):
    poses = [look_at([1.0 + 0.3 * i, 1.0, 1.5], [3.0, 3.0, 1.2]) for i in range(n_views)]
    xyz = np.array([3.0, 3.0, 1.2]) + rng.uniform(-0.8, 0.8, (n_points, 3))
    return poses, xyz


def test_triangulation_exact_correspondences_sub_mm():
    rng = np.random.default_rng(0)
    poses, xyz = views_and_points(rng)
    kps, pm = [], []
    for p in poses:
        uv, ok = CAM.project(p.transform(xyz))
        assert ok.all()
        kps.append(uv.astype(np.float32))
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            idx = np.arange(len(xyz))
            pm.append((i, j, np.stack([idx, idx], axis=1)))
    tracks = build_tracks([len(k) for k in kps], pm)
    assert tracks.num_tracks == len(xyz)
    # An outlier observation: image 3's keypoint of point 0 moved by 20 px.
    kps[3][0] += 20
    out, valid, inlier = triangulate_tracks(tracks, kps, [CAM] * 4, poses, BaselineConfig(min_tri_angle_deg=1.0))
    assert valid.all()
    first = tracks.image == 0
    truth = xyz[tracks.keypoint[first]]
    err = np.linalg.norm(out[tracks.track[first]] - truth, axis=1)
    assert err.max() < 1e-3  # float32 keypoints limit this; the outlier is dropped
    bad = (tracks.image == 3) & (tracks.keypoint == 0)
    assert not inlier[bad].any() and inlier[~bad].all()


def test_small_angle_tracks_dropped():
    rng = np.random.default_rng(1)
    p0 = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 1.2])
    p1 = look_at([1.001, 1.0, 1.5], [3.0, 3.0, 1.2])  # 1 mm baseline
    xyz = np.array([3.0, 3.0, 1.2]) + rng.uniform(-0.5, 0.5, (20, 3))
    kps = [CAM.project(p.transform(xyz))[0].astype(np.float32) for p in (p0, p1)]
    t = build_tracks([20, 20], [(0, 1, np.stack([np.arange(20)] * 2, axis=1))])
    _, valid, _ = triangulate_tracks(t, kps, [CAM] * 2, [p0, p1], BaselineConfig())
    assert not valid.any()


def test_verify_matches_uses_known_pose():
    rng = np.random.default_rng(2)
    poses, xyz = views_and_points(rng, 2, 50)
    k0, k1 = (CAM.project(p.transform(xyz))[0] for p in poses)
    pairs = np.stack([np.arange(50), np.arange(50)], axis=1)
    pairs[:10, 1] = np.roll(pairs[:10, 1], 1)  # ten wrong matches
    m = verify_matches(Matches(pairs, np.ones(50, np.float32)), k0, k1, CAM, CAM, *poses, max_px=2.0)
    assert set(m.pairs[:, 0].tolist()) >= set(range(10, 50))
    assert len(m) <= 50 - 8  # a wrong match may lie on the epipolar line by chance


def test_config_validation():
    with pytest.raises(LimlocError):
        BaselineConfig(pairs_per_image=0)
    with pytest.raises(LimlocError):
        BaselineConfig(max_reproj_px=0)


def test_image_only_map_on_rendered_scene():
    """SIFT on rendered views: most triangulated points lie within a centimetre of the surface."""
    scene = make_room_scene(seed=5)
    poses = [look_at([1.0 + 0.15 * i, 1.0, 1.5], [3.0, 2.8, 1.0]) for i in range(5)]
    views, feats = [], {}
    for i, p in enumerate(poses):
        name = f"r{i}.png"
        views.append(View(name, None, CAM, p))
        feats[name] = extract_features(render(scene, CAM, p, supersample=1).image, FeatureConfig(max_keypoints=1500))
    xyz, pok, st, _ = triangulate_map(views, feats, BaselineConfig(pairs_per_image=4))
    assert st.pairs == 10 and st.points > 200 and 0 < st.lift_ratio < 1
    # Compare each lifted keypoint of image 0 with the surface point under it.
    v0 = views[0]
    lifted = np.flatnonzero(pok[v0.name] >= 0)
    dirs = CAM.unproject(feats[v0.name].keypoints[lifted].astype(np.float64)) @ v0.pose.R
    t, prim = cast(scene, v0.pose.center, dirs)
    truth = v0.pose.center + t[:, None] * dirs
    err = np.linalg.norm(xyz[pok[v0.name][lifted]] - truth, axis=1)
    assert (prim >= 0).all()
    assert np.median(err) < 0.01
