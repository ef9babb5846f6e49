"""Generated scenes: exact depth, visibility ground truth, the embedded demo dataset."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from limloc import synthetic as syn
from limloc.camera import Camera, Pose
from limloc.cloud import load_cloud
from limloc.dataset import load_dataset, read_depth
from limloc.errors import LimlocError

SMALL = Camera("PINHOLE", 80, 60, (62.5, 62.5, 40.0, 30.0))  # the demo camera's field of view


@pytest.fixture(scope="module")
def room() -> syn.Scene:
    return syn.make_room_scene(syn.DEMO_SEED)


# ---------------------------------------------------------------------------- geometry


def test_box_faces_point_outward_and_room_faces_inward():
    box = syn.Box("b", (1.0, 2.0, 3.0), (2.0, 4.0, 6.0), yaw_deg=30)
    for s in syn.box_surfaces(box, 0):
        mid = s.origin + (s.u + s.v) / 2
        assert np.dot(s.normal, mid - np.asarray(box.center)) > 0
    room = syn.Box("room", (0, 0, 0), (2, 2, 2), inward=True)
    for s in syn.box_surfaces(room, 0):
        assert np.dot(s.normal, s.origin + (s.u + s.v) / 2) < 0


def test_look_at_convention():
    eye, target = np.array([1.0, 2.0, 1.5]), np.array([4.0, 2.0, 1.5])
    pose = syn.look_at(eye, target)
    np.testing.assert_allclose(pose.center, eye, atol=1e-12)
    np.testing.assert_allclose(pose.transform(target[None])[0], [0, 0, 3.0], atol=1e-12)
    # Looking along +x with z up: world -y is image right, world +z is image up.
    right, up = pose.transform([[4.0, 1.0, 1.5], [4.0, 2.0, 2.5]])
    assert right[0] > 0 and abs(right[1]) < 1e-12
    assert up[1] < 0 and abs(up[0]) < 1e-12
    with pytest.raises(LimlocError):
        syn.look_at(eye, eye + [0, 0, 1.0])


@pytest.mark.parametrize("yaw", [0.0, 30.0])
def test_rendered_depth_of_a_plane_is_analytic(yaw):
    # A wall 0.2 m thick whose -x face is the plane n.x = d, seen obliquely from a tilted camera.
    wall = syn.Box("wall", (4.0, 0.3, 0.5), (0.2, 30.0, 30.0), yaw_deg=yaw)
    scene = syn.Scene((wall,), seed=1)
    n = -wall.rotation[:, 0]
    d = n @ (np.asarray(wall.center) + 0.1 * n)
    cam = Camera("PINHOLE", 64, 48, (40.0, 42.0, 31.0, 25.0))
    pose = syn.look_at([0.2, 0.1, 0.4], [3.0, 1.6, 1.2])
    r = syn.render(scene, cam, pose, color=False)
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    rays = cam.unproject(uv) @ pose.R  # world directions with camera z = 1
    depth = (d - n @ pose.center) / (rays @ n)
    assert (r.prim_ids >= 0).all() and (r.surface_ids == 1).all()  # all on the -x face
    np.testing.assert_allclose(r.depth.ravel(), depth, atol=1e-5, rtol=0)
    np.testing.assert_allclose(r.points.reshape(-1, 3) @ n, d, atol=1e-9)
    # The points are the depth back-projected: they re-project onto their pixel centres.
    cam_pts = pose.transform(r.points.reshape(-1, 3))
    np.testing.assert_allclose(cam_pts[:, 2], depth, atol=1e-9)
    uv_back, ok = cam.project(cam_pts)
    assert ok.all()
    np.testing.assert_allclose(uv_back, uv, atol=1e-6)


def test_cloud_points_land_on_pixels_with_their_depth(room):
    xyz, sid = syn.sample_surface_points(room, spacing=0.08, seed=3, return_surface=True)
    pose = syn.yaw_pitch_pose([1.2, 1.8, 1.5], 10.0, -10.0)
    r = syn.render(room, SMALL, pose, color=False)
    vis = syn.true_visible_mask(room, xyz, SMALL, pose)
    assert vis.sum() > 300
    p, s = xyz[vis], sid[vis]
    cam_pts = pose.transform(p)
    uv, _ = SMALL.project(cam_pts)
    px = np.clip(np.rint(uv).astype(int), 0, [SMALL.width - 1, SMALL.height - 1])
    same = r.surface_ids[px[:, 1], px[:, 0]] == s
    assert same.mean() > 0.95  # the rest sit on a surface edge within half a pixel
    # On the same plane, the rendered pixel-centre point is within the pixel footprint.
    # On the same plane, the rendered pixel-centre point is within the pixel's footprint: half a
    # pixel diagonal (angle sqrt(0.5)/f at most) at the ray's length, stretched by the incidence.
    normals = np.stack([x.normal for x in room.surfaces])[s[same]]
    ray = p[same] - pose.center
    dist = np.linalg.norm(ray, axis=1)
    cos = np.abs((normals * ray).sum(1)) / dist
    footprint = np.sqrt(0.5) * dist / SMALL.focal_lengths[0] / np.maximum(cos, 1e-3)
    rendered = r.points[px[same, 1], px[same, 0]]
    assert (np.linalg.norm(rendered - p[same], axis=1) <= 1.05 * footprint + 1e-6).all()
    z = cam_pts[same, 2]
    d = r.depth[px[same, 1], px[same, 0]]
    assert (np.abs(d - z) <= 1.05 * footprint + 1e-5).all()


# ---------------------------------------------------------------------------- visibility


def test_true_visible_mask_matches_an_analytic_occluder():
    # A 1 m square occluder at z in [2, 2.1] in front of a back wall at z = 4.
    scene = syn.Scene((syn.Box("front", (0, 0, 2.05), (1.0, 1.0, 0.1)), syn.Box("back", (0, 0, 4.1), (8, 8, 0.2))))
    cam = Camera("PINHOLE", 100, 100, (50.0, 50.0, 50.0, 50.0))
    pose = Pose.identity()
    g = np.linspace(-3.9, 3.9, 79)
    xx, yy = np.meshgrid(g, g)
    back = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, 4.0)], 1)
    vis = syn.true_visible_mask(scene, back, cam, pose)
    # Analytic: the ray to (x, y, 4) crosses z = 2 at (x/2, y/2); hidden inside the square.
    inside = (np.abs(back[:, 0] / 2) < 0.5) & (np.abs(back[:, 1] / 2) < 0.5)
    uv, _ = cam.project(back)
    in_frustum = cam.in_image(uv)
    edge = (np.abs(np.abs(back[:, :2] / 2) - 0.5) < 0.01).any(1)
    np.testing.assert_array_equal(vis[~edge], (in_frustum & ~inside)[~edge])
    assert (~vis[inside]).all()
    # A front-face point is visible, the same point pushed behind the face is not.
    assert syn.true_visible_mask(scene, [[0.1, 0.1, 2.0], [0.1, 0.1, 2.05]], cam, pose).tolist() == [True, False]


def test_occluders_boxes_and_ray_hits():
    # The same square occluder (box 0) at z in [2, 2.1] in front of a back wall (box 1) at z = 4.
    scene = syn.Scene((syn.Box("front", (0, 0, 2.05), (1.0, 1.0, 0.1)), syn.Box("back", (0, 0, 4.1), (8, 8, 0.2))))
    cam = Camera("PINHOLE", 100, 100, (50.0, 50.0, 50.0, 50.0))
    pose = Pose.identity()
    pts = np.array([[0.2, 0.2, 4.0],    # wall, behind the occluder
                    [3.0, 0.0, 4.0],    # wall, in the open
                    [0.1, 0.1, 2.0],    # occluder's front face
                    [0.1, 0.1, 2.1],    # occluder's own back face
                    [0.1, 0.1, 3.0]])   # in the air
    assert syn.point_boxes(scene, pts).tolist() == [1, 1, 0, 0, -1]
    assert syn.occluding_boxes(scene, pts, cam, pose).tolist() == [0, 1, 0, 0, 0]
    # Ray hits: the pixel of (x, y, 2) on the front face, the wall beside it; a miss is NaN.
    uv, _ = cam.project(np.array([[0.1, -0.2, 2.0], [3.0, 1.0, 4.0]]))
    np.testing.assert_allclose(syn.ray_hit_points(scene, cam, pose, uv), [[0.1, -0.2, 2.0], [3.0, 1.0, 4.0]], atol=1e-9)
    away = Pose(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # looking down -z: nothing there
    assert np.isnan(syn.ray_hit_points(scene, cam, away, [[50.0, 50.0]])).all()


def test_partition_and_mezzanine_hide_points(room):
    xyz, sid = syn.sample_surface_points(room, spacing=0.05, seed=0, return_surface=True)
    names = np.array([s.name for s in room.surfaces])[sid]
    # West of the partition, looking east at it: the box behind it is hidden, its face is seen.
    pose = syn.look_at([1.5, 1.45, 1.2], [3.0, 1.2, 0.9])
    vis = syn.true_visible_mask(room, xyz, SMALL, pose)
    uv, ok = SMALL.project(pose.transform(xyz))
    in_view = ok & SMALL.in_image(np.nan_to_num(uv, nan=-1e9))
    box_d = np.char.startswith(names, "box_d")
    assert (in_view & box_d).sum() > 50 and not vis[box_d].any()
    west_face = names == "partition-x"
    assert vis[west_face & in_view].mean() > 0.95
    # Under the slab looking up: its underside is seen, its top and the crates on it are not.
    pose = syn.yaw_pitch_pose([5.0, 1.2, 1.5], 90.0, 60.0)
    vis = syn.true_visible_mask(room, xyz, SMALL, pose, margin_px=1e6)  # ignore the frustum
    top = (names == "mezzanine+z") | np.char.startswith(names, "mezz_")
    assert top.sum() > 100 and not vis[top].any()
    in_front = pose.transform(xyz)[:, 2] > 0
    assert vis[(names == "mezzanine-z") & in_front].mean() > 0.9


# ---------------------------------------------------------------------------- cloud


def test_surface_samples_are_on_surfaces_with_the_requested_density(room):
    xyz, sid = syn.sample_surface_points(room, spacing=0.05, seed=0, return_surface=True)
    n = np.stack([s.normal for s in room.surfaces])[sid]
    o = np.stack([s.origin for s in room.surfaces])[sid]
    np.testing.assert_allclose(((xyz - o) * n).sum(1), 0, atol=1e-12)
    for j, box in enumerate(room.boxes):
        if not box.inward:  # nothing inside a solid box other than its own faces
            assert not box.contains(xyz[np.array([s.box for s in room.surfaces])[sid] != j], -1e-3).any()
    wall = [k for k, s in enumerate(room.surfaces) if s.name == "room-y"][0]
    area = room.surfaces[wall].area - 1.0 * 1.2 - 1.7 * 0.15  # the cabinet and the slab touch it
    assert abs((sid == wall).sum() * 0.05**2 / area - 1) < 0.02
    sampled = {room.surfaces[k].name for k in np.unique(sid)}
    assert "cabinet-y" not in sampled and "crate_a-z" not in sampled and "cabinet+x" in sampled
    with pytest.raises(LimlocError):
        syn.sample_surface_points(room, spacing=0.0)
    assert abs(len(syn.sample_surface_points(room, count=20_000)) / 20_000 - 1) < 0.05


def test_sampling_a_plain_triangle_mesh_is_uniform():
    import trimesh

    mesh = trimesh.Trimesh([[0, 0, 1], [2, 0, 1], [2, 1, 1], [0, 1, 1]], [[0, 1, 2], [0, 2, 3]], process=False)
    xyz = syn.sample_surface_points(mesh, spacing=0.02, seed=1)
    assert len(xyz) == 5000
    np.testing.assert_array_equal(xyz[:, 2], 1.0)
    assert xyz[:, :2].min() >= 0 and (xyz[:, :2].max(0) <= [2, 1]).all()
    np.testing.assert_allclose(xyz[:, :2].mean(0), [1.0, 0.5], atol=0.03)
    assert abs((xyz[:, 0] < 1).mean() - 0.5) < 0.03  # no bias towards either triangle
    np.testing.assert_array_equal(xyz, syn.sample_surface_points(mesh, spacing=0.02, seed=1))


def test_rendered_colour_is_the_shaded_surface_texture(room):
    a = syn.render(room, SMALL, syn.yaw_pitch_pose([1.0, 2.0, 1.5], 0.0, -5.0), supersample=1)
    hit = a.prim_ids.ravel() >= 0
    pts, sid = a.points.reshape(-1, 3)[hit], a.surface_ids.ravel()[hit]
    expect = np.clip(syn.surface_colors(room, pts, sid) + 0.5, 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(a.image.reshape(-1, 3)[hit], expect)
    assert a.image.std() > 20  # textured, not flat


# ---------------------------------------------------------------------------- demo dataset


def test_demo_dataset_loads_with_depth_everywhere(demo_dataset):
    ds = load_dataset(demo_dataset, load_points=True)
    assert len(ds.references) == syn.DEMO_N_REF and len(ds.queries) == syn.DEMO_N_QUERY
    assert ds.has_depth and ds.has_query_gt and all(q.depth_path for q in ds.queries)
    assert 200_000 <= len(ds.cloud) <= 500_000 and ds.cloud.rgb is not None
    assert {v.camera for v in ds.references + ds.queries} == {syn.DEMO_CAMERA}
    # Stored depth is the exact rendered depth, quantised to millimetres.
    scene = syn.load_scene(demo_dataset / "scene.json")
    view = ds.queries[3]
    r = syn.render(scene, view.camera, view.pose, color=False)
    assert np.abs(read_depth(view.depth_path) - r.depth).max() <= 0.0005 + 1e-6


def test_demo_views_have_plenty_of_sift_keypoints(demo_dataset):
    sift = cv2.SIFT_create()
    for name in ("reference/images/ref_000.jpg", "reference/images/ref_013.jpg", "query/images/query_005.jpg"):
        img = cv2.imread(str(demo_dataset / name), cv2.IMREAD_GRAYSCALE)
        assert len(sift.detect(img)) >= 500, name


def test_demo_scene_regenerates_identically(demo_dataset, room):
    assert json.loads((demo_dataset / "scene.json").read_text()) == room.to_json()
    refs, queries = syn.demo_poses(room)
    for split, prefix, poses in (("reference", "ref", refs), ("query", "query", queries)):
        stored = json.loads((demo_dataset / split / "extrinsics.json").read_text())
        assert list(stored) == [f"{prefix}_{i:03d}.jpg" for i in range(len(poses))]
        # numpy releases differ in the last bit of sin/cos, so the poses agree to rounding, not
        # to the byte (writing is byte-identical within one install: the test below).
        for name, p in zip(stored, poses):
            np.testing.assert_allclose(np.array(stored[name]["world_from_cam"]), p.world_from_cam(), rtol=0, atol=1e-12)
    xyz, rgb = syn.sample_cloud(room, syn.DEMO_CLOUD_SPACING, syn.DEMO_SEED)
    stored = load_cloud(demo_dataset / "pointcloud.ply")
    np.testing.assert_array_equal(stored.xyz, xyz)
    # Colours come from texel lookups: a last-bit difference moves a few samples across a texel
    # edge (measured with numpy 2.4.6: 0.37 % of points); a changed texture changes most of them.
    differ = np.any(stored.rgb != rgb, axis=1)
    assert differ.mean() < 0.01, differ.mean()


def test_scene_dataset_writing_is_byte_identical(tmp_path):
    boxes = (syn.Box("room", (0, 0, 1), (3, 2, 2), inward=True), syn.Box("b", (0.5, 0.2, 0.3), (0.4, 0.4, 0.6)))
    scene = syn.Scene(boxes, seed=5, light=(0, 0, 1.8))
    cam = Camera("PINHOLE", 32, 24, (25.0, 25.0, 16.0, 12.0))
    refs = [syn.look_at([-1.0, -0.5, 1.2], [0.5, 0.2, 0.5]), syn.look_at([-1.0, 0.5, 1.2], [0.5, 0.2, 0.5])]
    query = [syn.look_at([-1.1, 0.0, 1.3], [0.5, 0.2, 0.5])]
    outs = [syn.write_scene_dataset(tmp_path / f"d{i}", scene, refs, query, cam, cloud_spacing=0.1, seed=2)
            for i in range(2)]
    files = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*") if p.is_file())
    assert len(files) == 12
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f
    ds = load_dataset(outs[0])
    assert ds.has_depth and ds.has_query_gt
    assert syn.load_scene(outs[0] / "scene.json") == scene


def test_bad_scene_input_raises(tmp_path):
    with pytest.raises(LimlocError):
        syn.Box("b", (0, 0, 0), (1, 0, 1))
    with pytest.raises(LimlocError):
        syn.Box("b", (0, 0, 0), (1, 1, 1), skip_faces=("top",))
    bad = tmp_path / "scene.json"
    bad.write_text(json.dumps({"format": syn.SCENE_FORMAT, "version": 1, "boxes": [{"name": "x"}]}))
    with pytest.raises(LimlocError, match="scene.json"):
        syn.load_scene(bad)
