"""kapture import: a generated street capture (rig of three cameras, one of them fisheye, a
spinning LiDAR with per-point times, depth maps) written with the kapture package's own writers
and imported back: poses against the analytic trajectory, the deskewed cloud against the true
surfaces, the end-to-end localization, and every bad input of the kapture catalogue."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from limloc import checks
from limloc.camera import Camera, Pose
from limloc.cli import main
from limloc.cloud import load_scan, save_ply
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.evaluate import pose_errors, recall
from limloc.localize import read_results
from limloc.synthetic_capture import (
    US,
    SpinningLidar,
    StreetCapture,
    camera_from_rig,
    make_street_scene,
    surface_distance,
    write_depth_records,
    write_kapture,
    write_street_kapture,
)
from limloc.trajectory import Trajectory
from tests.test_bad_input import assert_fails_cleanly

pytest.importorskip("kapture")


# ---------------------------------------------------------------------------- trajectory


def test_interpolation_is_exact_for_the_capture_motion_and_refuses_gaps():
    cap = StreetCapture(make_street_scene(texel=0.05), {}, yaw_rate_deg_s=7.0)
    times = np.arange(0.0, 4.01, 0.25)
    samples = [cap.rig_from_world(t) for t in times]
    traj = Trajectory.from_poses(times, samples, max_gap_s=0.3)
    t = np.random.default_rng(0).uniform(0, 4, 200)
    R, c = traj.interpolate(t)
    R_true, c_true = cap.world_from_rig(t)
    assert np.abs(R - R_true).max() < 1e-12 and np.abs(c - c_true).max() < 1e-12
    # A sample time gives the sample exactly; the last one too.
    R, c = traj.interpolate(times)
    assert np.array_equal(c, np.stack([p.center for p in samples]))
    with pytest.raises(LimlocError, match="not covered"):
        traj.interpolate([4.2])
    with pytest.raises(LimlocError, match="not covered"):
        traj.interpolate([-0.01])
    gappy = Trajectory.from_poses(np.delete(times, [5, 6]), [s for i, s in enumerate(samples) if i not in (5, 6)],
                                  max_gap_s=0.3)
    assert gappy.covers([1.0, 1.3, 2.0]).tolist() == [True, False, True]


def test_sweep_points_are_in_the_sensor_frame_of_their_own_time():
    cap = StreetCapture(make_street_scene(texel=0.05), {}, lidar=SpinningLidar(rings=8, azimuth_step_deg=3.0))
    xyz, dt, world = cap.sweep(1.0)
    assert len(xyz) > 500 and dt.min() >= 0 and dt.max() < 0.1
    R_wr, c_wr = cap.world_from_rig(1.0 + dt)
    rig = cap.lidar_from_rig.inverse().transform(xyz)
    placed = np.einsum("nij,nj->ni", R_wr, rig) + c_wr
    assert np.abs(placed - world).max() < 1e-9
    assert np.percentile(surface_distance(cap.scene, world), 99) < 1e-6


# ---------------------------------------------------------------------------- the street capture


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """Mapping (24 images, 120 sweeps, 8 depth maps) and query (12 images) kaptures, imported."""
    root = tmp_path_factory.mktemp("street")
    mapping, query, cap = write_street_kapture(root / "kapture", map_period_s=1.5, query_period_s=3.0, depth=True)
    ds = root / "ds"
    assert main(["import", "kapture", str(mapping), str(ds), "--query", str(query)]) == 0
    return {"root": root, "mapping": mapping, "query": query, "capture": cap, "ds": ds}


def _surface_distance(scene, xyz: np.ndarray, n: int = 200_000) -> np.ndarray:
    """Distances of a fixed random sample of the cloud to the true surfaces (all of it is slow)."""
    pick = np.random.default_rng(0).choice(len(xyz), min(n, len(xyz)), replace=False)
    return surface_distance(scene, xyz[pick])


def _true_pose(cap: StreetCapture, name: str) -> Pose:
    camera, stamp = name.split("/")
    return cap.camera_pose(camera, int(Path(stamp).stem) / US)


def test_poses_equal_the_trajectory(street):
    ds = load_dataset(street["ds"])
    cap = street["capture"]
    assert len(ds.references) == 24 and len(ds.queries) == 12
    assert {v.camera.model for v in ds.references} == {"PINHOLE", "OPENCV_FISHEYE"}
    for v in ds.references + ds.queries:
        # Record times sit between the 20 Hz trajectory samples: every pose is interpolated.
        assert int(Path(v.name).stem) % 50_000 != 0
        assert np.abs(v.pose.matrix() - _true_pose(cap, v.name).matrix()).max() < 1e-9, v.name


def test_deskewed_cloud_is_on_the_surfaces(street):
    ds = load_dataset(street["ds"], load_points=True)
    d = _surface_distance(street["capture"].scene, ds.cloud.xyz)
    assert np.median(d) < 1e-3
    assert (d < 0.005).mean() > 0.995
    import json

    meta = json.loads((street["ds"] / "import.json").read_text())
    assert meta["sweeps"] == 120 and meta["sweeps_deskewed"] == 120 and meta["depth_maps"] == 8
    assert meta["trajectory"]["speed_median_m_s"] == pytest.approx(1.5, abs=1e-6)


def test_without_deskew_the_sweeps_smear(street, tmp_path):
    out = tmp_path / "raw"
    (tmp_path / "m").mkdir()
    m = Path(shutil.copytree(street["mapping"], tmp_path / "m" / "mapping"))
    (m / "sensors" / "records_depth.txt").unlink()  # the LiDAR alone
    assert main(["import", "kapture", str(m), str(out), "--deskew", "off"]) == 0
    d = _surface_distance(street["capture"].scene, load_dataset(out, load_points=True).cloud.xyz)
    # 1.5 m/s over a 0.1 s sweep: up to 15 cm where the motion is across a surface.
    assert np.percentile(d, 90) > 0.03 and d.max() > 0.1


def test_depth_records_alone_fuse_onto_the_surfaces(street, tmp_path):
    m = Path(shutil.copytree(street["mapping"], tmp_path / "mapping"))
    (m / "sensors" / "records_lidar.txt").unlink()
    out = tmp_path / "ds"
    assert main(["import", "kapture", str(m), str(out)]) == 0
    d = _surface_distance(street["capture"].scene, load_dataset(out, load_points=True).cloud.xyz)
    assert np.median(d) < 1e-3 and (d < 0.005).mean() > 0.99


def test_a_kapture_without_lidar_takes_a_cloud_file(street, tmp_path):
    out = tmp_path / "ds"
    cloud = street["ds"] / "pointcloud.ply"
    # The query kapture has cameras and a trajectory but no sweeps.
    assert main(["import", "kapture", str(street["query"]), str(out), "--cloud", str(cloud)]) == 0
    ds = load_dataset(out, load_points=True)
    assert len(ds.references) == 12 and len(ds.cloud) == len(load_dataset(street["ds"], load_points=True).cloud)
    assert main(["import", "kapture", str(street["query"]), str(tmp_path / "none")]) == 2
    # A registered scan as E57 (one scan in its own frame, placed by its scan_from_world pose) gives
    # the same cloud, to the file's storage precision.
    from limloc.camera import Pose
    from limloc.cloud import load_cloud
    from limloc.synthetic_capture import write_e57

    c = load_cloud(cloud)
    shift = np.array([0.0, 0.0, 0.5])
    e57 = write_e57(tmp_path / "scan.e57", [(c.xyz + shift, c.rgb, Pose(np.eye(3), shift))], [])
    assert main(["import", "kapture", str(street["query"]), str(tmp_path / "ds57"), "--cloud", str(e57)]) == 0
    got = load_dataset(tmp_path / "ds57", load_points=True).cloud
    assert len(got) == len(ds.cloud) and np.abs(np.sort(got.xyz, axis=0) - np.sort(ds.cloud.xyz, axis=0)).max() < 1e-5


def build_and_localize(dataset: Path, work: Path) -> dict:
    """build-map then localize an imported dataset's queries; recall against its ground truth."""
    m, loc = work / "map", work / "loc"
    assert main(["build-map", str(dataset), str(m), "--quiet"]) == 0
    assert main(["localize", str(m), str(dataset), str(loc), "--quiet"]) == 0
    ds = load_dataset(dataset)
    t, r = pose_errors(read_results(loc / "results.txt"), {q.name: q.pose for q in ds.queries})
    return recall(t, r)


def test_import_build_localize(street, tmp_path):
    assert build_and_localize(street["ds"], tmp_path)["5cm_5deg"] >= 95.0


def test_info_reports_the_capture(street, capsys):
    assert main(["info", str(street["ds"])]) == 0
    out = capsys.readouterr().out
    assert "sweeps           120 (deskew on)" in out
    assert "trajectory       12.00 s" in out and "1.50 m/s" in out


def _shift_trajectories(k: Path, shift: np.ndarray) -> None:
    """Move a kapture's world by ``shift``: every device_from_world t becomes t - R shift."""
    def move(ln: str) -> str:
        if ln.startswith("#") or not ln.strip():
            return ln
        f = [x.strip() for x in ln.split(",")]
        pose = Pose.from_qvec_wxyz([float(v) for v in f[2:6]], [float(v) for v in f[6:9]])
        t = pose.t - pose.R @ shift
        return ", ".join(f[:6] + [repr(float(v)) for v in t])
    _lines(k / "sensors" / "trajectories.txt", lambda ls: [move(ln) for ln in ls])


def test_a_capture_2000_km_away_fuses_the_same_cloud(tiny_kapture, tmp_path):
    shift = np.array([2.0e6, 0.0, 0.0])
    far = Path(shutil.copytree(tiny_kapture, tmp_path / "far"))
    _shift_trajectories(far, shift)
    for k, out in ((tiny_kapture, "ds_here"), (far, "ds_far")):
        assert main(["import", "kapture", str(k), str(tmp_path / out), "--quiet"]) == 0
    here = load_dataset(tmp_path / "ds_here", load_points=True)
    there = load_dataset(tmp_path / "ds_far", load_points=True)
    from scipy.spatial import cKDTree

    a, b = here.cloud.xyz, there.cloud.xyz - shift
    assert abs(len(a) - len(b)) <= 1e-4 * len(a) and len(a) > 1000
    # The same voxel means, but for points within rounding of a voxel face (the generated walls
    # lie on voxel faces): one in 10,000 may fall into the neighbouring voxel.
    d, _ = cKDTree(a).query(b)
    assert (d < 1e-6).mean() > 0.999
    for v, w in zip(here.references, there.references):
        assert np.linalg.norm(v.pose.center + shift - w.pose.center) < 1e-6


# ---------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def tiny_kapture(tmp_path_factory) -> Path:
    """A 2 s capture: one 160x120 camera at three times, coarse sweeps, two depth maps."""
    cam = Camera("PINHOLE", 160, 120, (110.0, 110.0, 80.0, 60.0))
    cap = StreetCapture(make_street_scene(texel=0.05), {"cam_front": (cam, camera_from_rig(0.0, (0.3, 0, 0)))},
                        lidar=SpinningLidar(rings=8, azimuth_step_deg=4.0), duration_s=2.0)
    out = write_kapture(cap, tmp_path_factory.mktemp("tinyk") / "k", [0.513, 1.013, 1.513], supersample=1)
    return write_depth_records(cap, out, [0.513, 1.013])


def _lines(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def _data(k: Path, kind: str) -> list[str]:
    return [ln for ln in (k / "sensors" / kind).read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def _edit_first(k: Path, kind: str, fn) -> None:
    first = _data(k, kind)[0]
    _lines(k / "sensors" / kind, lambda ls: [fn(ln) if ln == first else ln for ln in ls])


def _field(line: str, i: int, value: str) -> str:
    f = [x.strip() for x in line.split(",")]
    f[i] = value
    return ", ".join(f)


def _record_path(k: Path, kind: str) -> Path:
    return k / "sensors" / "records_data" / _data(k, kind)[0].split(",")[2].strip()


def _drop_trajectory(k: Path, lo_us: int, hi_us: int) -> None:
    def keep(ln):
        return ln.startswith("#") or not (lo_us < int(ln.split(",")[0]) < hi_us)
    _lines(k / "sensors" / "trajectories.txt", lambda ls: [ln for ln in ls if keep(ln)])


def _late_sweep(k: Path) -> None:
    p = _record_path(k, "records_lidar.txt")
    scan = load_scan(p)
    save_ply(p, scan.xyz, {"t": scan.time + 5.0}, dtype="f4")


def _small_image(k: Path) -> None:
    import cv2

    cv2.imwrite(str(_record_path(k, "records_camera.txt")), np.zeros((80, 100, 3), np.uint8))


CORRUPT_KAPTURE = {
    "kapture-missing": lambda k: shutil.rmtree(k),
    "kapture-no-sensors": lambda k: (k / "sensors" / "sensors.txt").unlink(),
    "kapture-record-sensor": lambda k: _edit_first(k, "records_camera.txt", lambda ln: _field(ln, 1, "ghost")),
    "kapture-record-kind": lambda k: _edit_first(k, "records_lidar.txt", lambda ln: _field(ln, 1, "cam_front")),
    "kapture-record-file": lambda k: _record_path(k, "records_camera.txt").unlink(),
    "kapture-record-timestamp": lambda k: _edit_first(k, "records_camera.txt", lambda ln: _field(ln, 0, "12abc")),
    "kapture-rig-sensor": lambda k: _lines(k / "sensors" / "rigs.txt",
                                           lambda ls: ls + ["rig, ghost, 1, 0, 0, 0, 0, 0, 0"]),
    "kapture-trajectory-device": lambda k: _lines(k / "sensors" / "trajectories.txt",
                                                  lambda ls: ls + ["0, ghost, 1, 0, 0, 0, 0, 0, 0"]),
    "kapture-trajectory-pose": lambda k: _edit_first(k, "trajectories.txt", lambda ln: _field(ln, 2, "one")),
    "kapture-uncovered": lambda k: _edit_first(k, "records_camera.txt", lambda ln: _field(ln, 0, "99000000")),
    "kapture-gap": lambda k: _drop_trajectory(k, 0, 1_400_000),
    "kapture-no-pose": lambda k: _lines(k / "sensors" / "rigs.txt",
                                        lambda ls: [ln for ln in ls if "cam_front" not in ln]),
    "kapture-camera-model": lambda k: _lines(
        k / "sensors" / "sensors.txt",
        lambda ls: ["cam_front, cam_front, camera, UNKNOWN_CAMERA, 160, 120"
                    if ln.startswith("cam_front,") else ln for ln in ls]),
    "kapture-camera-params": lambda k: _lines(
        k / "sensors" / "sensors.txt",
        lambda ls: [ln.rsplit(",", 1)[0] if ln.startswith("cam_front,") else ln for ln in ls]),
    "kapture-image-size": _small_image,
    "kapture-point-file": lambda k: _record_path(k, "records_lidar.txt").write_bytes(
        _record_path(k, "records_lidar.txt").read_bytes()[:400]),
    "kapture-point-time": _late_sweep,
    "kapture-depth-size": lambda k: _record_path(k, "records_depth.txt").write_bytes(b"\0" * 100),
}


KAPTURE_CHECKS = [c for c in checks.CAPTURE_CHECKS if "import kapture" in c.commands]


@pytest.mark.parametrize("model, params", [
    ("FULL_OPENCV", "110, 111, 80, 60, 0.01, 0, 0, 0, 0, 0, 0, 0"),
    ("FOV", "110, 110, 80, 60, 0.5"),
    ("SIMPLE_RADIAL_FISHEYE", "110, 80, 60, 0.01"),
    ("RADIAL_FISHEYE", "110, 80, 60, 0.01, 0.001"),
    ("THIN_PRISM_FISHEYE", "110, 110, 80, 60, 0.01, 0, 0, 0, 0, 0, 0, 0"),
])
def test_every_colmap_model_of_kapture_imports(model, params, tiny_kapture, tmp_path):
    k = Path(shutil.copytree(tiny_kapture, tmp_path / "k"))
    _lines(k / "sensors" / "sensors.txt", lambda ls: [f"cam_front, cam_front, camera, {model}, 160, 120, {params}"
                                                      if ln.startswith("cam_front,") else ln for ln in ls])
    assert main(["import", "kapture", str(k), str(tmp_path / "ds"), "--quiet"]) == 0
    cams = {v.camera for v in load_dataset(tmp_path / "ds").references}
    assert cams == {Camera(model, 160, 120, tuple(float(x) for x in params.split(",")))}


def test_every_kapture_check_has_its_bad_input():
    assert set(CORRUPT_KAPTURE) == {c.id for c in KAPTURE_CHECKS}


def test_the_tiny_kapture_imports(tiny_kapture, tmp_path):
    assert main(["import", "kapture", str(tiny_kapture), str(tmp_path / "ds")]) == 0
    assert len(load_dataset(tmp_path / "ds").references) == 3


@pytest.mark.parametrize("check", KAPTURE_CHECKS, ids=lambda c: c.id)
def test_bad_kapture(check, tiny_kapture, tmp_path, capfd):
    k = Path(shutil.copytree(tiny_kapture, tmp_path / "k"))
    CORRUPT_KAPTURE[check.id](k)
    line = assert_fails_cleanly(["import", "kapture", str(k), str(tmp_path / "ds"), "--quiet"], capfd, tmp_path / "ds",
                                check.message)
    # Records' faults name the file and its line.
    if check.input.endswith(".txt") and check.id not in ("kapture-no-sensors",):
        assert ".txt:" in line, line
