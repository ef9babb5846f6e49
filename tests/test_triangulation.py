"""COLMAP's point triangulator from known poses (limloc.triangulation), `limloc triangulate`, and
maps read back the way other tools read them (pycolmap; hloc's h5 and pairs layout)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from limloc.baseline import BaselineConfig, build_baseline_map
from limloc.camera import COLMAP_PIXEL_OFFSET, Camera
from limloc.dataset import View, load_dataset
from limloc.synthetic import look_at
from limloc.triangulation import (
    PairMatches,
    essential_matrix,
    posed_reconstruction,
    triangulate_colmap,
    write_database,
)

CAM = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def exact_scene(n_views=6, n_points=400, seed=0):
    """Views around a cloud of points, every point seen by every view; keypoint k of each image is point k."""
    rng = np.random.default_rng(seed)
    target = np.array([3.0, 3.0, 1.2])
    poses = [look_at([1.0 + 0.25 * i, 0.8 + 0.05 * i, 1.5], target) for i in range(n_views)]
    xyz = target + rng.uniform(-0.6, 0.6, (n_points, 3))
    views, kps = [], {}
    for i, p in enumerate(poses):
        uv, ok = CAM.project(p.transform(xyz))
        assert ok.all() and CAM.in_image(uv).all()
        name = f"img_{i}.png"
        views.append(View(name, None, CAM, p))
        kps[name] = uv.astype(np.float32)
    return views, kps, xyz


def all_pairs(n, n_points):
    idx = np.arange(n_points)
    m = np.stack([idx, idx], axis=1)
    return [PairMatches(i, j, m, m) for i in range(n) for j in range(i + 1, n)]


def point_errors(views, xyz_true, xyz, pok):
    """3D error of each triangulated point (keypoint k is true point k in every image)."""
    errs = []
    for v in views:
        has = np.flatnonzero(pok[v.name] >= 0)
        errs.append(np.linalg.norm(xyz[pok[v.name][has]] - xyz_true[has], axis=1))
    return np.concatenate(errs)


def test_noise_free_matches_give_sub_millimetre_points():
    views, kps, truth = exact_scene()
    xyz, rgb, pok, rec = triangulate_colmap(views, kps, all_pairs(len(views), len(truth)))
    assert len(xyz) > 0.95 * len(truth) and rgb.shape == xyz.shape
    err = point_errors(views, truth, xyz, pok)
    assert np.median(err) < 1e-3 and err.max() < 5e-3
    # The poses are COLMAP's input and stay exactly as given.
    for image_id, v in enumerate(views, start=1):
        np.testing.assert_allclose(rec.image(image_id).cam_from_world().matrix(), v.pose.matrix()[:3], atol=1e-12)


def test_colmap_filters_drop_injected_outlier_matches():
    views, kps, truth = exact_scene(seed=1)
    rng = np.random.default_rng(3)
    pairs = []
    for p in all_pairs(len(views), len(truth)):
        m = p.verified.copy()
        bad = rng.choice(len(m), len(m) // 10, replace=False)  # 10 % of every pair's matches wrong
        m[bad, 1] = rng.permutation(m[bad, 1])
        pairs.append(PairMatches(p.i, p.j, m, m))
    xyz, _, pok, _ = triangulate_colmap(views, kps, pairs)
    # Keypoint k observes point k in every image: a Point3D holding two different keypoint indices
    # took a wrong match.
    owner = np.full(len(xyz), -1)
    mixed = 0
    for v in views:
        has = np.flatnonzero(pok[v.name] >= 0)
        pid = pok[v.name][has]
        first = owner[pid] < 0
        owner[pid[first]] = has[first]
        mixed += int((owner[pid] != has).sum())
    assert len(xyz) > 0.8 * len(truth)
    assert mixed <= 0.005 * sum(int((pok[v.name] >= 0).sum()) for v in views)
    assert np.median(point_errors(views, truth, xyz, pok)) < 1e-3


def test_database_round_trips(tmp_path):
    views, kps, truth = exact_scene(n_views=3, n_points=50)
    rng = np.random.default_rng(0)
    pairs = []
    for p in all_pairs(3, 50):
        raw = np.concatenate([p.raw, rng.integers(0, 50, (5, 2))])
        pairs.append(PairMatches(p.i, p.j, raw, p.verified[:40]))
    rec = posed_reconstruction(views, kps)
    path = write_database(tmp_path / "database.db", rec, kps, [v.pose for v in views], pairs)
    db = pycolmap.Database.open(str(path))
    try:
        # pycolmap 4: one trivial rig per camera, one frame per image.
        assert db.num_rigs() == db.num_cameras() == 1 and db.num_frames() == db.num_images() == 3
        assert {f.frame_id for f in db.read_all_frames()} == set(rec.frames)
        assert {r.rig_id for r in db.read_all_rigs()} == set(rec.rigs)
        cam = db.read_camera(1)
        assert cam.model.name == "PINHOLE" and list(cam.params) == list(CAM.params)
        for image_id, v in enumerate(views, start=1):
            im = db.read_image(image_id)
            assert im.name == v.name and im.camera_id == 1 and im.frame_id == rec.image(image_id).frame_id
            kp = db.read_keypoints(image_id)[:, :2]
            np.testing.assert_array_equal(kp, kps[v.name] + np.float32(COLMAP_PIXEL_OFFSET))
        for p in pairs:
            np.testing.assert_array_equal(db.read_matches(p.i + 1, p.j + 1), p.raw)
            tvg = db.read_two_view_geometry(p.i + 1, p.j + 1)
            assert tvg.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            np.testing.assert_array_equal(tvg.inlier_matches, p.verified)
            rel = views[p.j].pose @ views[p.i].pose.inverse()
            np.testing.assert_allclose(tvg.cam2_from_cam1.matrix(), rel.matrix()[:3], atol=1e-12)
    finally:
        db.close()


def test_essential_matrix_holds_for_scene_points():
    views, kps, truth = exact_scene(n_views=2, n_points=20)
    rel = views[1].pose @ views[0].pose.inverse()
    x0 = CAM.unproject(kps[views[0].name].astype(np.float64))
    x1 = CAM.unproject(kps[views[1].name].astype(np.float64))
    residual = np.einsum("ni,ij,nj->n", x1, essential_matrix(rel), x0)
    assert np.abs(residual).max() < 1e-5


def test_too_little_to_triangulate_is_an_error():
    from limloc.errors import LimlocError

    views, kps, truth = exact_scene(n_views=2, n_points=20)
    with pytest.raises(LimlocError, match="at least two"):
        triangulate_colmap(views[:1], kps, [])
    empty = np.zeros((0, 2), np.int64)
    with pytest.raises(LimlocError, match="no verified matches"):
        triangulate_colmap(views, kps, [PairMatches(0, 1, empty, empty)])


# ---------------------------------------------------------------------------- maps read back by other tools


def hloc_pair_key(name0: str, name1: str) -> str:
    """hloc's documented pair group name: both names with '/' as '-', joined by '/'."""
    return name0.replace("/", "-") + "/" + name1.replace("/", "-")


def read_like_hloc(map_dir: Path) -> tuple[dict, list[tuple[str, str]], dict]:
    """features.h5, pairs.txt and matches.h5 read from hloc's layout, independently of limloc.mapio.

    features: {name: (keypoints (N, 2) float32, descriptors (D, N))}; pairs: [(name0, name1)];
    matches: {(name0, name1): matches0 (N0,)} for the pairs of pairs.txt.
    """
    feats = {}
    with h5py.File(map_dir / "features.h5", "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Group) and "keypoints" in obj:
                feats[name] = (obj["keypoints"][()], obj["descriptors"][()])
        f.visititems(visit)
    pairs_file = map_dir / "pairs.txt"  # LiM-Loc maps match nothing, so they have none
    text = pairs_file.read_text() if pairs_file.is_file() else ""
    pairs = [tuple(line.split()) for line in text.splitlines() if line.strip()]
    matches = {}
    if pairs:
        with h5py.File(map_dir / "matches.h5", "r") as f:
            for a, b in pairs:
                key = hloc_pair_key(a, b)
                matches[(a, b)] = f[key]["matches0"][()]
    return feats, pairs, matches


def check_model_invariants(map_dir: Path, feats: dict) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    rec.read(str(map_dir / "sfm"))
    assert rec.num_images() == len(feats) and rec.num_reg_images() == rec.num_images()
    for image_id, im in rec.images.items():
        kp, desc = feats[im.name]
        assert kp.dtype == np.float32 and kp.ndim == 2 and kp.shape[1] == 2
        assert desc.ndim == 2 and desc.shape[1] == len(kp)
        assert im.num_points2D() == len(kp)
        xy = np.array([p.xy for p in im.points2D]).reshape(-1, 2)
        np.testing.assert_allclose(xy, kp + 0.5, atol=1e-4)
    n_obs = 0
    for pid, pt in rec.points3D.items():
        assert pt.track.length() >= 1 and np.isfinite(pt.xyz).all()
        for el in pt.track.elements:
            assert rec.exists_image(el.image_id)
            im = rec.image(el.image_id)
            assert el.point2D_idx < im.num_points2D()
            assert im.points2D[el.point2D_idx].point3D_id == pid
            uv = im.project_point(pt.xyz)
            assert uv is not None and np.isfinite(uv).all()
            n_obs += 1
    assert n_obs == rec.compute_num_observations() and rec.num_points3D() > 0
    return rec


@pytest.fixture(scope="module")
def small_demo(demo_dataset, tmp_path_factory):
    """The demo scene with its first 8 reference images (keeps the builds short)."""
    ds = load_dataset(demo_dataset)
    return replace(ds, references=tuple(sorted(ds.references, key=lambda v: v.name)[:8]))


@pytest.fixture(scope="module")
def colmap_map(small_demo, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tri") / "map"
    st = build_baseline_map(small_demo, out, BaselineConfig(triangulator="colmap"))
    assert st.points > 500 and st.triangulator == "colmap"
    return out


def test_triangulated_map_reads_back_like_hloc_and_pycolmap(colmap_map):
    feats, pairs, matches = read_like_hloc(colmap_map)
    rec = check_model_invariants(colmap_map, feats)
    assert pairs and all(a in feats and b in feats for a, b in pairs)
    for (a, b), m0 in matches.items():
        assert m0.shape == (len(feats[a][0]),) and np.issubdtype(m0.dtype, np.integer)
        assert ((m0 == -1) | ((m0 >= 0) & (m0 < len(feats[b][0])))).all()
    # The verified matches in COLMAP's database are a subset of the raw matches.h5 pairs.
    db = pycolmap.Database.open(str(colmap_map / "database.db"))
    try:
        ids = {db.read_image(i).name: i for i in range(1, db.num_images() + 1)}
        a, b = pairs[0]
        inl = db.read_two_view_geometry(ids[a], ids[b]).inlier_matches
        assert len(inl) and (matches[(a, b)][inl[:, 0]] == inl[:, 1]).all()
    finally:
        db.close()
    stats = json.loads((colmap_map / "stats.json").read_text())
    assert stats["points"] == rec.num_points3D()
    assert stats["mean_track_length"] == pytest.approx(rec.compute_mean_track_length(), rel=1e-9)
    assert stats["mean_reprojection_px"] == pytest.approx(rec.compute_mean_reprojection_error(), rel=0.05)


def test_lidar_map_reads_back_like_hloc_and_pycolmap(small_demo, tmp_path):
    from limloc.build import BuildConfig, build_map

    build_map(small_demo, tmp_path / "map", BuildConfig())
    feats, pairs, _ = read_like_hloc(tmp_path / "map")
    assert set(feats) == {v.name for v in small_demo.references} and pairs == []
    check_model_invariants(tmp_path / "map", feats)


def test_colmap_points_lie_on_the_demo_surface(colmap_map, small_demo, demo_dataset):
    """SIFT matches on the rendered demo views: COLMAP's points lie on the true surface."""
    from limloc.mapio import load_map
    from limloc.synthetic import cast, load_scene

    scene = load_scene(demo_dataset / "scene.json")
    m = load_map(colmap_map)
    errs = []
    for v in small_demo.references:
        ids = m.point3d_ids(v.name)
        has = np.flatnonzero(ids >= 0)
        dirs = v.camera.unproject(m.keypoints[v.name][has].astype(np.float64)) @ v.pose.R
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        t, prim = cast(scene, v.pose.center, dirs)
        errs.append(np.linalg.norm(m.points_xyz(ids[has]) - (v.pose.center + t[:, None] * dirs), axis=1))
    e = np.concatenate(errs)
    assert np.median(e) < 0.005 and np.mean(e < 0.05) > 0.95


# ---------------------------------------------------------------------------- the command


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "limloc.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def test_triangulate_command_writes_an_hloc_map(demo_dataset, tmp_path):
    out = tmp_path / "map"
    r = cli("triangulate", demo_dataset, out, "--quiet", "--pairs-per-image", "5")
    assert r.returncode == 0, r.stderr
    assert "points from 26 images (colmap)" in r.stdout and "mean track length" in r.stdout
    assert {p.name for p in out.iterdir()} == {"sfm", "features.h5", "pairs.txt", "matches.h5", "database.db",
                                              "stats.json"}
    stats = json.loads((out / "stats.json").read_text())
    assert stats["config"]["pairs_per_image"] == 5 and stats["config"]["bundle_adjust"] is True
    feats, pairs, _ = read_like_hloc(out)
    assert len(pairs) == stats["pairs"]
    check_model_invariants(out, feats)
    # The map localizes with the same command as a LiM-Loc map.
    r = cli("localize", out, demo_dataset, tmp_path / "loc", "--max-queries", "2")
    assert r.returncode == 0, r.stderr


def test_triangulate_reuses_a_maps_features(colmap_map, small_demo, tmp_path):
    from limloc.mapio import read_features_h5

    out = tmp_path / "again"
    st = build_baseline_map(small_demo, out, BaselineConfig(triangulator="colmap"),
                            features=read_features_h5(colmap_map / "features.h5"))
    a = json.loads((colmap_map / "stats.json").read_text())
    assert st.points == a["points"] and st.verified_matches == a["verified_matches"]


def one_line_error(r, *needles):
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def subset_dataset(src: Path, dst: Path, names: list[str]) -> Path:
    """A copy of a dataset's JSON with only ``names`` as references (images linked, not copied)."""
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("images", "depth"), symlinks=True)
    for split in ("reference", "query"):
        (dst / split / "images").symlink_to((src / split / "images").resolve())
    for f in ("intrinsics.json", "extrinsics.json"):
        d = json.loads((src / "reference" / f).read_text())
        (dst / "reference" / f).write_text(json.dumps({k: v for k, v in d.items() if k in names}))
    return dst


def test_bad_input_is_a_one_line_error(demo_dataset, tmp_path, colmap_map):
    ds = load_dataset(demo_dataset)
    names = sorted(v.name for v in ds.references)
    one = subset_dataset(demo_dataset, tmp_path / "one", names[:1])
    r = cli("triangulate", one, tmp_path / "m1", "--quiet")
    one_line_error(r, "at least two reference images")
    assert not (tmp_path / "m1").exists()

    # Two references facing away from each other: pairs exist only if the angle allows, and
    # nothing they match survives the known-pose check.
    poses = {v.name: v.pose for v in ds.references}
    far = max(names[1:], key=lambda n: -float(poses[names[0]].viewing_direction @ poses[n].viewing_direction))
    apart = subset_dataset(demo_dataset, tmp_path / "apart", [names[0], far])
    r = cli("triangulate", apart, tmp_path / "m2", "--quiet", "--max-pair-angle", "180")
    one_line_error(r, "no verified matches")
    assert not (tmp_path / "m2").exists()

    # features.h5 of another dataset (the 8-image map's file for the 26-image demo).
    r = cli("triangulate", demo_dataset, tmp_path / "m3", "--quiet", "--features-h5", colmap_map / "features.h5")
    one_line_error(r, "features.h5", "another dataset")
    assert not (tmp_path / "m3").exists()
