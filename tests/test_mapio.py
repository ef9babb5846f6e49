"""hloc-format maps: COLMAP model + features.h5 written, read back by pycolmap, validated."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from limloc.camera import Camera, Pose
from limloc.dataset import View
from limloc.errors import LimlocError
from limloc.features import Features
from limloc.mapio import load_map, read_features_h5, write_reference_map

CAM_A = Camera("PINHOLE", 64, 48, (50.0, 52.0, 32.0, 24.0))
CAM_B = Camera("SIMPLE_RADIAL", 80, 60, (60.0, 40.0, 30.0, 0.01))


def rotation(seed) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def make_map_inputs(n_points=40, seed=0):
    """Three views, random keypoints, shared points so tracks span images."""
    rng = np.random.default_rng(seed)
    views = [
        View("a.png", Path("a.png"), CAM_A, Pose(rotation(1), [0.1, 0.2, 0.3])),
        View("sub/b.png", Path("b.png"), CAM_A, Pose(rotation(2), [1.0, 0.0, -1.0])),
        View("c.jpg", Path("c.jpg"), CAM_B, Pose(rotation(3), [0.0, -2.0, 0.5])),
    ]
    xyz = rng.normal(size=(n_points, 3))
    colors = rng.integers(0, 256, size=(n_points, 3)).astype(np.uint8)
    feats, pok = {}, {}
    for i, v in enumerate(views):
        n = 25 + 5 * i
        w, h = v.camera.size
        feats[v.name] = Features(
            (rng.random((n, 2)) * [w - 1, h - 1]).astype(np.float32),
            rng.random((n, 16)).astype(np.float32),
            rng.random(n).astype(np.float32),
            v.camera.size,
        )
        # Points 0..4 are never used; -1 for a third of the keypoints.
        idx = rng.integers(5, n_points, size=n)
        idx[rng.random(n) < 0.33] = -1
        pok[v.name] = idx
    # Same point twice in one image, and in all images.
    pok["a.png"][:2] = 7
    pok["sub/b.png"][0] = 7
    pok["c.jpg"][3] = 7
    return views, feats, xyz, pok, colors


def test_round_trip(tmp_path):
    views, feats, xyz, pok, colors = make_map_inputs()
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok, colors)
    assert (out / "sfm" / "images.bin").is_file() and (out / "features.h5").is_file()
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())

    rec = pycolmap.Reconstruction(str(out / "sfm"))
    assert rec.num_images() == 3 and rec.num_cameras() == 2
    used = np.unique(np.concatenate([p[p >= 0] for p in pok.values()]))
    assert rec.num_points3D() == len(used)
    h5 = read_features_h5(out / "features.h5")
    by_name = {im.name: im for im in rec.images.values()}

    expected_hits = {}  # cloud point index -> set of (image name, keypoint index)
    for v in views:
        im = by_name[v.name]
        kp = h5[v.name].keypoints
        assert len(im.points2D) == len(kp) == len(feats[v.name])
        xy = np.array([p.xy for p in im.points2D])
        np.testing.assert_array_equal(xy, kp.astype(np.float64) + 0.5)
        pose = Pose.from_rigid3d(im.cam_from_world())
        np.testing.assert_allclose(pose.matrix(), v.pose.matrix(), atol=1e-12)
        assert Camera.from_colmap(im.camera) == v.camera
        for k in np.flatnonzero(pok[v.name] >= 0):
            expected_hits.setdefault(int(pok[v.name][k]), set()).add((v.name, int(k)))
            pid = im.points2D[int(k)].point3D_id
            np.testing.assert_array_equal(rec.points3D[pid].xyz, xyz[pok[v.name][k]])
        for k in np.flatnonzero(pok[v.name] < 0):
            assert not im.points2D[int(k)].has_point3D()

    id_to_name = {iid: im.name for iid, im in rec.images.items()}
    seen = set()
    for pid, p in rec.points3D.items():
        # Each Point3D is exactly one input point; its track lists every keypoint that hit it.
        src = int(np.flatnonzero((xyz == p.xyz).all(axis=1))[0])
        track = {(id_to_name[e.image_id], e.point2D_idx) for e in p.track.elements}
        assert track == expected_hits[src]
        np.testing.assert_array_equal(p.color, colors[src])
        seen.add(src)
    assert seen == set(expected_hits)
    shared = [p for p in rec.points3D.values() if (p.xyz == xyz[7]).all()][0]
    assert shared.track.length() == len(expected_hits[7]) >= 4


def _point_by_point(views, feats, xyz, pok, colors):
    """The model as pycolmap builds it one Point3D at a time: the reference the map's bulk
    writer must equal."""
    rec = pycolmap.Reconstruction()
    cams = {}
    for image_id, v in enumerate(views, start=1):
        if v.camera not in cams:
            cams[v.camera] = len(cams) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model=v.camera.model, width=v.camera.width, height=v.camera.height,
                params=list(v.camera.params), camera_id=cams[v.camera]))
        kp = feats[v.name].keypoints.astype(np.float64).reshape(-1, 2) + 0.5
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=v.name, keypoints=kp, camera_id=cams[v.camera], image_id=image_id),
            v.pose.to_rigid3d())
    tracks: dict[int, list] = {}
    for image_id, v in enumerate(views, start=1):
        for k in np.flatnonzero(pok[v.name] >= 0):
            tracks.setdefault(int(pok[v.name][k]), []).append(pycolmap.TrackElement(image_id, int(k)))
    for p in sorted(tracks):
        rec.add_point3D(xyz[p], pycolmap.Track(tracks[p]),
                        colors[p] if colors is not None else np.zeros(3, np.uint8))
    rec.update_point_3d_errors()
    return rec


@pytest.mark.parametrize("with_colors, block", [(True, None), (False, None), (True, 7)])
def test_the_model_is_the_one_pycolmap_builds_point_by_point(tmp_path, monkeypatch, with_colors, block):
    from limloc import mapio

    if block is not None:  # points3D assembled in many blocks
        monkeypatch.setattr(mapio, "POINTS3D_BLOCK", block)
    views, feats, xyz, pok, colors = make_map_inputs(n_points=3000, seed=4)
    # Long tracks, points seen twice in one image, an image with no keypoints, one that hits none.
    rng = np.random.default_rng(5)
    for v in views[:2]:
        pok[v.name] = np.where(rng.random(len(pok[v.name])) < 0.8, rng.integers(5, 40, len(pok[v.name])), -1)
    views.append(View("empty.png", Path("e.png"), CAM_A, Pose(rotation(6), [0.0, 0.0, 1.0])))
    feats["empty.png"] = Features(np.zeros((0, 2), np.float32), np.zeros((0, 16), np.float32),
                                  np.zeros(0, np.float32), CAM_A.size)
    pok["empty.png"] = np.zeros(0, np.int64)
    views.append(View("blind.png", Path("f.png"), CAM_B, Pose(rotation(7), [0.0, 1.0, 0.0])))
    feats["blind.png"] = feats["c.jpg"]
    pok["blind.png"] = np.full(len(feats["c.jpg"]), -1)
    colors = colors if with_colors else None
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok, colors)
    ref = tmp_path / "ref"
    ref.mkdir()
    expected = _point_by_point(views, feats, xyz, pok, colors)
    assert expected.num_points3D() > 30 and max(p.track.length() for p in expected.points3D.values()) >= 5
    assert any(p.error > 0 for p in expected.points3D.values())
    expected.write_binary(str(ref))
    for f in sorted(ref.iterdir()):
        assert (out / "sfm" / f.name).read_bytes() == f.read_bytes(), f.name
    assert not [p for p in out.rglob("*") if p.name.startswith(".points-")]


def test_a_map_without_points_has_its_images(tmp_path):
    views, feats, xyz, pok, _ = make_map_inputs()
    pok = {k: np.full(len(v), -1) for k, v in pok.items()}
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok)
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    assert rec.num_points3D() == 0 and rec.num_images() == 3
    assert [len(rec.images[i].points2D) for i in (1, 2, 3)] == [len(feats[v.name]) for v in views]


def test_load_map(tmp_path):
    views, feats, xyz, pok, colors = make_map_inputs()
    write_reference_map(tmp_path / "map", views, feats, xyz, pok)
    m = load_map(tmp_path / "map")
    assert m.names == sorted(v.name for v in views)
    for v in views:
        ids = m.point3d_ids(v.name)
        assert ids.dtype == np.int64 and ids.shape == (len(feats[v.name]),)
        np.testing.assert_array_equal(ids < 0, pok[v.name] < 0)
        hit = ids >= 0
        np.testing.assert_array_equal(m.points_xyz(ids[hit]), xyz[pok[v.name][hit]])
        assert m.camera(v.name) == v.camera
        np.testing.assert_allclose(m.pose(v.name).matrix(), v.pose.matrix(), atol=1e-12)
        np.testing.assert_array_equal(m.features[v.name].descriptors, feats[v.name].descriptors)
        np.testing.assert_array_equal(m.keypoints[v.name], feats[v.name].keypoints)
    assert m.num_points3D > 0
    with pytest.raises(LimlocError, match="no image named"):
        m.point3d_ids("nope.png")
    with pytest.raises(LimlocError, match="no Point3D"):
        m.points_xyz([10**6])


@pytest.mark.parametrize("kind", ["binary", "text"])
def test_a_maps_arrays_are_pycolmaps_objects(tmp_path, kind):
    """load_map reads a binary model's points2D and points3D as arrays (a text model through
    pycolmap's objects): the same ids, xy and xyz as pycolmap's objects give."""
    views, feats, xyz, pok, colors = make_map_inputs(n_points=400, seed=2)
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok, colors)
    if kind == "text":
        rec = pycolmap.Reconstruction(str(out / "sfm"))
        for f in (out / "sfm").iterdir():
            f.unlink()
        rec.write_text(str(out / "sfm"))
    m = load_map(out)
    rec = m.reconstruction
    for name in m.names:
        im = rec.image(m._image_of[name])
        want = np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D], np.int64)
        assert np.array_equal(m.point3d_ids(name), want) and m.point3d_ids(name).dtype == np.int64
    ids = np.array(sorted(rec.points3D), np.int64)
    assert len(ids) > 20
    assert np.array_equal(m.points_xyz(ids), np.array([rec.points3D[int(i)].xyz for i in ids]))
    assert np.array_equal(m.points_xyz(ids[::-1]), np.array([rec.points3D[int(i)].xyz for i in ids[::-1]]))


def test_image_without_keypoints(tmp_path):
    views, feats, xyz, pok, _ = make_map_inputs()
    feats["c.jpg"] = Features(np.zeros((0, 2)), np.zeros((0, 16)), np.zeros(0), CAM_B.size)
    pok["c.jpg"] = np.zeros(0, np.int64)
    write_reference_map(tmp_path / "map", views, feats, xyz, pok)
    m = load_map(tmp_path / "map")
    assert m.point3d_ids("c.jpg").shape == (0,)


def test_overwrite_and_existing(tmp_path):
    views, feats, xyz, pok, _ = make_map_inputs()
    out = tmp_path / "map"
    write_reference_map(out, views, feats, xyz, pok)
    with pytest.raises(LimlocError, match="exists"):
        write_reference_map(out, views, feats, xyz, pok)
    write_reference_map(out, views, feats, xyz, pok, overwrite=True, extra_files={"stats.json": "{}"})
    assert (out / "stats.json").read_text() == "{}"
    load_map(out)


def test_bad_inputs_write_nothing(tmp_path):
    views, feats, xyz, pok, _ = make_map_inputs()
    out = tmp_path / "map"
    bad = dict(pok, **{"a.png": pok["a.png"][:-1]})
    with pytest.raises(LimlocError, match="a.png"):
        write_reference_map(out, views, feats, xyz, bad)
    bad = dict(pok, **{"a.png": np.full_like(pok["a.png"], len(xyz))})
    with pytest.raises(LimlocError, match="out of range"):
        write_reference_map(out, views, feats, xyz, bad)
    with pytest.raises(LimlocError, match="no features"):
        write_reference_map(out, views, {}, xyz, pok)
    assert list(tmp_path.iterdir()) == []


def test_missing_and_corrupt(tmp_path):
    views, feats, xyz, pok, _ = make_map_inputs()
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok)
    with pytest.raises(LimlocError, match="map directory not found"):
        load_map(tmp_path / "nothing")

    (out / "features.h5").rename(tmp_path / "features.h5")
    with pytest.raises(LimlocError, match="features.h5: features file not found"):
        load_map(out)
    (out / "features.h5").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(LimlocError, match="features.h5: not a readable HDF5"):
        load_map(out)
    (tmp_path / "features.h5").rename(out / "features.h5")
    load_map(out)

    # One keypoint fewer than points2D.
    with h5py.File(out / "features.h5", "a") as h:
        kp = h["a.png/keypoints"][()]
        del h["a.png/keypoints"]
        h["a.png/keypoints"] = kp[:-1]
    with pytest.raises(LimlocError, match="'a.png' has 25 points2D .* but 24 keypoints"):
        load_map(out)
    # Right count, shifted keypoints (e.g. +0.5 forgotten).
    with h5py.File(out / "features.h5", "a") as h:
        del h["a.png/keypoints"]
        h["a.png/keypoints"] = kp + 0.5
    with pytest.raises(LimlocError, match="keypoints \\+ 0.5"):
        load_map(out)
    with h5py.File(out / "features.h5", "a") as h:
        del h["a.png"]
    with pytest.raises(LimlocError, match="'a.png'.*no features"):
        load_map(out)

    for p in (out / "sfm").iterdir():
        p.unlink()
    with pytest.raises(LimlocError, match="sfm: no COLMAP model"):
        load_map(out)
    (out / "sfm").rmdir()
    with pytest.raises(LimlocError, match="sfm: COLMAP model directory not found"):
        load_map(out)


@pytest.mark.parametrize("which", ["cameras", "rigs", "frames", "images", "points3D"])
@pytest.mark.parametrize("cut", [0.0, 0.5, 0.99, "pad"])
def test_truncated_or_padded_model_files(tmp_path, which, cut):
    # pycolmap itself can hang on these; load_map must answer with an error at once.
    views, feats, xyz, pok, _ = make_map_inputs()
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok)
    p = out / "sfm" / f"{which}.bin"
    data = p.read_bytes()
    p.write_bytes(data + b"\0" * 5 if cut == "pad" else data[: int(len(data) * cut)])
    with pytest.raises(LimlocError, match=f"{which}.bin: (truncated|5 unexpected trailing)"):
        load_map(out)


def test_semantically_bad_model(tmp_path):
    views, feats, xyz, pok, _ = make_map_inputs()
    out = write_reference_map(tmp_path / "map", views, feats, xyz, pok)
    # Well-formed records, but a Point3D's track names a keypoint that does not point back to it.
    other = tmp_path / "other"
    pok2 = {k: np.roll(v, 1) for k, v in pok.items()}
    write_reference_map(other, views, feats, xyz, pok2)
    (other / "sfm" / "points3D.bin").replace(out / "sfm" / "points3D.bin")
    with pytest.raises(LimlocError, match="sfm: unreadable COLMAP model"):
        load_map(out)
