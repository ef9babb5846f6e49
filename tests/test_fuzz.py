"""Property tests on messy input: nothing but LimlocError escapes, and valid input gives
well-shaped output. Bounded budgets (derandomized, no example database) keep the file fast and
reproducible; the known escapes are pinned by the xfail tests at the end."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from limloc.camera import CAMERA_MODELS, Camera, Pose
from limloc.cloud import save_cloud
from limloc.dataset import load_dataset, parse_camera, parse_pose
from limloc.errors import LimlocError
from limloc.lift import EDGE_MODES, LiftConfig, lift_keypoints
from limloc.virtual_image import VirtualImage, render_virtual_image
from limloc.visibility import MODES, VisibilityConfig, compute_visibility, katz_hpr, shell_compress

FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# JSON-representable values. Integers stay within float64's exact range: larger ones hit known
# bugs pinned below (test_huge_integers_*).
SCALARS = st.none() | st.booleans() | st.integers(-(2**53), 2**53) | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
JSON = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
                    max_leaves=20)
NUMBER = st.integers(-(2**53), 2**53) | st.floats(allow_nan=True, allow_infinity=True)


def call(fn, *args, **kwargs):
    """fn's result, or None when it raised LimlocError (any other exception fails the test)."""
    try:
        return fn(*args, **kwargs)
    except LimlocError as e:
        assert "\n" not in str(e)
        return None


# ---------------------------------------------------------------------------- dataset JSON


@st.composite
def camera_entries(draw):
    model = draw(st.sampled_from(sorted(CAMERA_MODELS)) | JSON)
    entry = {
        "model": model,
        "width": draw(st.integers(-5, 5000) | JSON),
        "height": draw(st.integers(-5, 5000) | JSON),
        "params": draw(st.lists(NUMBER, min_size=0, max_size=9) | JSON),
    }
    for key in draw(st.sets(st.sampled_from(sorted(entry)), max_size=2)):
        del entry[key]
    return draw(st.just(entry) | JSON)


@FUZZ
@given(camera_entries())
def test_parse_camera(entry):
    cam = call(parse_camera, entry, "intrinsics.json['x']")
    if cam is not None:
        assert cam.model in CAMERA_MODELS and len(cam.params) == CAMERA_MODELS[cam.model]
        assert cam.width > 0 and cam.height > 0 and all(math.isfinite(p) for p in cam.params)
        assert cam.K().shape == (3, 3)


def rotation(q) -> np.ndarray:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


QUATS = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3)


@st.composite
def pose_entries(draw):
    kind = draw(st.sampled_from(["rigid", "perturbed", "json"]))
    if kind == "json":
        return draw(JSON | st.fixed_dictionaries({"world_from_cam": JSON}))
    T = np.eye(4)
    T[:3, :3] = rotation(draw(QUATS))
    T[:3, 3] = draw(st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3))
    if kind == "perturbed":
        i, j = draw(st.integers(0, 3)), draw(st.integers(0, 3))
        T[i, j] = draw(NUMBER)
    return {"world_from_cam": T.tolist()}


@FUZZ
@given(pose_entries())
def test_parse_pose(entry):
    pose = call(parse_pose, entry, "extrinsics.json['x']")
    if pose is not None:
        assert np.isfinite(pose.R).all() and np.isfinite(pose.t).all()
        np.testing.assert_allclose(pose.R @ pose.R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(pose.R) > 0


NAMES = st.text(st.characters(blacklist_categories=("Cs",)), min_size=0, max_size=30)


@pytest.fixture(scope="module")
def cloud_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("fuzzcloud") / "pointcloud.ply"
    save_cloud(p, np.random.default_rng(0).normal(size=(50, 3)))
    return p


@FUZZ
@given(intr=st.dictionaries(NAMES, camera_entries(), max_size=3) | JSON,
       extr=st.none() | st.dictionaries(NAMES, pose_entries(), max_size=3) | JSON,
       raw=st.booleans())
def test_load_dataset(cloud_file, intr, extr, raw):
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "pointcloud.ply").symlink_to(cloud_file)
        (root / "reference").mkdir()
        # raw: a text that may not even be JSON (the JSON dump cut short).
        text = json.dumps(intr)
        (root / "reference/intrinsics.json").write_text(text[: len(text) // 2] if raw else text)
        if extr is not None:
            (root / "reference/extrinsics.json").write_text(json.dumps(extr))
        ds = call(load_dataset, root, check_images=False, load_points=True)
        if ds is not None:
            assert len(ds.references) >= 1 and len(ds.cloud) == 50
            assert all(v.pose is not None for v in ds.references)


# ---------------------------------------------------------------------------- point arrays

CAM = Camera("PINHOLE", 24, 18, (20.0, 20.0, 12.0, 9.0))
CAMERAS = st.sampled_from([
    CAM,
    Camera("SIMPLE_RADIAL", 24, 18, (18.0, 12.0, 9.0, 0.3)),
    Camera("OPENCV", 24, 18, (20.0, 21.0, 12.0, 9.0, -0.2, 0.05, 0.001, -0.001)),
    Camera("OPENCV_FISHEYE", 24, 18, (15.0, 15.0, 12.0, 9.0, 0.1, -0.05, 0.0, 0.0)),
])
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def clouds(draw):
    """(N, 3) float64 points: random, duplicated, coplanar, collinear, scaled 1e-300..1e300, non-finite."""
    n = draw(st.integers(0, 40))
    kind = draw(st.sampled_from(["normal", "dups", "plane", "line", "origin", "raw"]))
    if kind == "raw":
        return draw(hnp.arrays(np.float64, (n, 3), elements=FLOATS))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    p = rng.normal(size=(n, 3)) + [0, 0, 3]
    if kind == "dups" and n:
        p = p[rng.integers(0, max(1, n // 4), n)]
    elif kind == "plane":
        p[:, 2] = 3.0 if draw(st.booleans()) else 0.0  # facing the camera, or through its centre
    elif kind == "line":
        p = np.outer(rng.uniform(0.5, 4, n), rng.normal(size=3)) + (0 if draw(st.booleans()) else [0, 0, 3])
    elif kind == "origin":
        p[: n // 2] = 0.0
    p = p * 10.0 ** draw(st.integers(-300, 300) | st.just(0))
    if n and draw(st.booleans()):
        p[draw(st.integers(0, n - 1)), draw(st.integers(0, 2))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return p


@st.composite
def poses(draw):
    if draw(st.booleans()):
        return Pose.identity()
    return Pose(rotation(draw(QUATS)), draw(st.lists(st.floats(-5, 5), min_size=3, max_size=3)))


@st.composite
def vis_configs(draw):
    return VisibilityConfig(mode=draw(st.sampled_from(MODES)), fast=draw(st.booleans()),
                            hpr_exponent=draw(st.floats(0, 6)), frustum_margin_px=draw(st.floats(0, 20)))


@FUZZ
@given(clouds(), CAMERAS, poses(), vis_configs())
def test_compute_visibility(xyz, camera, pose, config):
    vis = call(compute_visibility, xyz, camera, pose, config)
    if np.isfinite(xyz).all() and (len(xyz) == 0 or np.abs(xyz).max() < 1e100):
        # Finite clouds are valid input (beyond ~1e154 m squared distances overflow: a
        # LimlocError, not a result).
        assert vis is not None
    if vis is not None:
        m = len(vis.frustum_idx)
        assert vis.frustum_idx.dtype == np.int64 and vis.visible.dtype == bool and vis.visible.shape == (m,)
        assert np.all(np.diff(vis.frustum_idx) > 0) and (m == 0 or 0 <= vis.frustum_idx.min() <= vis.frustum_idx.max() < len(xyz))
        assert vis.shelled is None or vis.shelled.shape == (m, 3)
        assert set(vis.visible_idx.tolist()) <= set(vis.frustum_idx.tolist())


@FUZZ
@given(clouds(), st.floats(0, 1e6) | FLOATS)
def test_katz_hpr_and_shell(points, radius_factor):
    d = np.linalg.norm(points, axis=1) if len(points) else np.zeros(0)
    with np.errstate(all="ignore"):
        radius = float(np.nanmax(d, initial=0.0)) * (1 + abs(radius_factor)) if np.isfinite(radius_factor) else radius_factor
    vis = call(katz_hpr, points, radius)
    if vis is not None:
        assert vis.shape == (len(points),) and vis.dtype == bool
    sh = call(shell_compress, points, 1.0, 2.0)
    if sh is not None:
        assert sh.shape == points.shape
        mag = np.abs(points[points != 0])
        # Within [1e-100, 1e100] squared distances neither overflow nor lose digits to underflow.
        if np.isfinite(points).all() and (mag.size == 0 or (mag.min() > 1e-100 and mag.max() < 1e100)):
            r = np.linalg.norm(sh, axis=1)
            assert np.all((r == 0) | ((r >= 1 - 1e-6) & (r <= 2 + 1e-6)))


@FUZZ
@given(clouds(), CAMERAS, poses(), st.none() | st.floats(1e-4, 1.0), st.sampled_from(["surround", "nearest"]),
       st.data())
def test_render_virtual_image(xyz, camera, pose, spacing, occlusion, data):
    n = len(xyz)
    idx = data.draw(st.lists(st.integers(0, max(n - 1, 0)), max_size=n)) if n else []
    vimg = call(render_virtual_image, xyz, np.asarray(idx, np.int64), camera, pose, spacing=spacing, occlusion=occlusion)
    if np.isfinite(xyz).all() and (n == 0 or np.abs(xyz).max() < 1e100):
        assert vimg is not None
    if vimg is not None:
        assert vimg.index.shape == vimg.depth.shape == (camera.height, camera.width)
        assert vimg.index.dtype == np.int64 and vimg.depth.dtype == np.float32
        occ = vimg.index >= 0
        assert set(vimg.index[occ].tolist()) <= set(idx)
        assert np.all(vimg.depth[~occ] == 0)


# Array elements must be exactly representable in the array's dtype (hypothesis rejects 1e30 in
# a float32 array): the extremes are float32 values, not float64 literals.
F32 = np.finfo(np.float32)
F32_EXTREMES = [float(v) for v in np.array([np.nan, np.inf, -np.inf, 1e30, -1e30, F32.max, -F32.max,
                                            F32.smallest_subnormal, -F32.tiny], np.float32)]
KEYPOINTS = hnp.arrays(np.float32, st.tuples(st.integers(0, 30), st.just(2)),
                       elements=st.floats(-50, 80, width=32) | st.sampled_from(F32_EXTREMES))


@FUZZ
@given(KEYPOINTS, st.integers(0, 2**16), st.floats(0, 6), st.sampled_from(EDGE_MODES), st.floats(0, 16))
def test_lift_keypoints(kp, seed, max_px, edge_mode, edge_radius):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(200, 3)) * [1, 1, 0.5] + [0, 0, 3]
    vimg = render_virtual_image(xyz, np.arange(200), CAM, Pose.identity())
    cfg = LiftConfig(max_px=max_px, edge_mode=edge_mode, edge_radius_px=edge_radius)
    lift = call(lift_keypoints, kp, vimg, cfg)
    if np.isfinite(kp).all():
        assert lift is not None
    if lift is not None:
        assert lift.point_idx.shape == lift.reason.shape == (len(kp),)
        assert lift.point_idx.dtype == np.int64 and lift.reason.dtype == np.uint8
        assert np.all((lift.point_idx == -1) | ((lift.point_idx >= 0) & (lift.point_idx < 200)))
        far = ~((kp[:, 0] > -10) & (kp[:, 0] < 40) & (kp[:, 1] > -10) & (kp[:, 1] < 30))
        assert np.all(lift.point_idx[far] == -1)  # far outside the image: nothing to lift


# ---------------------------------------------------------------------------- known escapes


def bug(reason: str, raises: type[BaseException]):
    return pytest.mark.xfail(strict=True, raises=raises, reason=reason)


def test_huge_integers_in_params():
    call(parse_camera, {"model": "PINHOLE", "width": 4, "height": 4, "params": [2**70, 1, 1, 1]}, "x")


def test_huge_integers_in_pose():
    call(parse_pose, {"world_from_cam": [[10**400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "x")


def test_huge_camera_size():
    with pytest.raises(LimlocError, match="camera size"):
        parse_camera({"model": "OPENCV", "width": 2**40, "height": 4, "params": [1, 1, 1, 1, 0, 0, 0, 0]}, "x")


@pytest.mark.parametrize("fn", [lambda p: katz_hpr(p, 10.0), lambda p: shell_compress(p, 1.0, 2.0)], ids=["katz_hpr", "shell_compress"])
def test_point_arrays_must_be_n_by_3(fn):
    for shape in ((6, 2), (4, 2)):
        try:
            fn(np.ones(shape))
        except LimlocError:
            continue
        raise AssertionError(f"points of shape {shape} accepted")


def test_lift_on_an_empty_virtual_image():
    empty = VirtualImage(np.zeros((0, 0), np.int64), np.zeros((0, 0), np.float32))
    lift = lift_keypoints(np.zeros((2, 2), np.float32), empty)
    assert (lift.point_idx == -1).all()


# ---------------------------------------------------------------------------- map directories

MAP_FILES = ("features.h5", "stats.json", "sfm/cameras.bin", "sfm/images.bin", "sfm/points3D.bin", "sfm/frames.bin",
             "sfm/rigs.bin")


@st.composite
def mutations(draw):
    """(file, how, where in [0, 1), bytes): a truncation, bit flips, an overwritten span or appended bytes."""
    return (draw(st.sampled_from(MAP_FILES)), draw(st.sampled_from(("truncate", "flip", "span", "append"))),
            draw(st.floats(0, 1, exclude_max=True)), draw(st.binary(min_size=1, max_size=48)))


def mutate(path: Path, how: str, where: float, data: bytes) -> None:
    raw = bytearray(path.read_bytes())
    i = int(where * len(raw))
    if how == "truncate":
        raw = raw[:i]
    elif how == "flip":
        for k, b in enumerate(data[:8]):
            raw[(i + 97 * k) % len(raw)] ^= 1 << (b % 8)
    elif how == "span":
        raw[i:i + len(data)] = data
    else:
        raw += data
    path.write_bytes(bytes(raw))


@settings(FUZZ, max_examples=80)
@given(mutations())
def test_map_reader_on_mangled_files(pristine, pristine_map, mutation):
    """Every reader of a map (localize's and qa's, the viewer's stats, the map's feature config) on
    a map with one file mangled: a one-line LimlocError, or a map of the same images."""
    import shutil

    from limloc.build import read_map_stats
    from limloc.evaluate import load_localization_map
    from limloc.localize import map_feature_config

    dataset = load_dataset(pristine)
    with tempfile.TemporaryDirectory() as tmp:
        m = Path(shutil.copytree(pristine_map, Path(tmp) / "map"))
        mutate(m / mutation[0], *mutation[1:])
        lmap = call(load_localization_map, m, dataset)
        if lmap is not None:
            assert sorted(lmap.names) == sorted(v.name for v in dataset.references)
            assert all(len(lmap.features[n]) == len(lmap.point_rows[n]) for n in lmap.names)
            assert all(((r >= -1) & (r < len(lmap.xyz))).all() for r in lmap.point_rows.values())
        call(read_map_stats, m)
        call(map_feature_config, m)
