"""Reference pose repair against the cloud (limloc.pose_refine, `limloc refine-poses`,
`limloc build-map --refine-poses`) on the demo scene with known registration errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from limloc.camera import Pose, pose_error
from limloc.dataset import load_dataset
from limloc.pose_refine import RefineConfig, localize_on_neighbours, neighbour_medians
from limloc.synthetic import write_perturbed_dataset

PERTURBED = {"ref_004.jpg": (0.02, 0.5), "ref_012.jpg": (0.05, 2.0), "ref_019.jpg": (0.03, 1.0)}


def cli(*args):
    return subprocess.run([sys.executable, "-m", "limloc.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=900)


def true_poses(demo_dataset) -> dict[str, Pose]:
    return {v.name: v.pose for v in load_dataset(demo_dataset).references}


@pytest.fixture(scope="module")
def runs(demo_dataset, tmp_path_factory):
    """build-map --refine-poses on the perturbed demo; refine-poses on the exact one."""
    root = tmp_path_factory.mktemp("refine")
    ds = write_perturbed_dataset(demo_dataset, root / "ds", PERTURBED)
    r = cli("build-map", ds, root / "map", "--quiet", "--refine-poses")
    assert r.returncode == 0, r.stderr
    r2 = cli("refine-poses", demo_dataset, root / "exact", "--quiet", "--workers", "2")
    assert r2.returncode == 0, r2.stderr
    return root, r2.stdout


def test_perturbed_poses_come_back(runs, demo_dataset):
    from limloc.mapio import load_map

    root, _ = runs
    truth = true_poses(demo_dataset)
    m = load_map(root / "map")
    for n, p in truth.items():
        dt, dr = pose_error(m.pose(n), p)
        if n in PERTURBED:
            assert dt < 0.002 and dr < 0.05, (n, dt, dr)
        else:
            assert dt < 0.001 and dr < 0.02, (n, dt, dr)
    stats = json.loads((root / "map" / "stats.json").read_text())
    pr = stats["pose_refinement"]
    assert pr["converged"] and pr["failed"] == 0 and set(pr["images"]) == set(truth)
    # The build took the refinement's lifts at the refined poses instead of lifting again.
    assert stats["run"]["lifted_before"] == len(truth) and stats["run"]["computed"] == 0
    # How far each pose moved: the perturbation, for the perturbed ones.
    for n, (dt, dr) in PERTURBED.items():
        assert pr["images"][n]["dt_m"] == pytest.approx(dt, abs=0.002)
        assert pr["images"][n]["dr_deg"] == pytest.approx(dr, abs=0.05)
    assert max(e["dt_m"] for n, e in pr["images"].items() if n not in PERTURBED) < 0.001
    # Their fit to the neighbours' final points, before and after: pixels to a fraction of one.
    for n in PERTURBED:
        e = pr["images"][n]
        assert e["score_start_px"] > 3.0 and e["score_px"] < 0.5 and not e.get("reverted")


def test_refinement_is_a_function_of_the_data(runs, demo_dataset):
    """From the perturbed start and from the exact one, the same poses."""
    from limloc.mapio import load_map

    root, stdout = runs
    m = load_map(root / "map")
    exact = {v.name: v.pose for v in load_dataset(root / "exact").references}
    for n, p in exact.items():
        dt, dr = pose_error(m.pose(n), p)
        assert dt < 0.001 and dr < 0.02, (n, dt, dr)
    report = json.loads((root / "exact" / "pose_refinement.json").read_text())
    assert report["converged"] and report["summary"]["max_dt_m"] < 0.001
    assert "poses refined" in stdout and "converged" in stdout
    # The written dataset links the source's images and cloud and is a complete dataset.
    ds = load_dataset(root / "exact")
    assert len(ds.references) == 26 and len(ds.queries) == 10 and ds.has_depth
    assert (root / "exact" / "pointcloud.ply").is_symlink()


def test_a_neighbour_with_a_wrong_pose_does_not_outvote_the_rest():
    """Neighbour 0 has most correspondences but points shifted 5 cm: the vote by neighbour keeps the others."""
    from limloc.camera import Camera
    from limloc.localize import LocalizeConfig
    from limloc.synthetic import look_at

    cam = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    pose = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 1.2])
    rng = np.random.default_rng(0)
    pts = np.array([3.0, 3.0, 1.2]) + rng.uniform(-0.8, 0.8, (1200, 3))
    kp = cam.project(pose.transform(pts))[0]
    src = np.repeat([0, 1, 2, 3], [600, 200, 200, 200])
    wrong = pts.copy()
    wrong[src == 0] += [0.05, 0.0, 0.0]
    pnp = LocalizeConfig(ransac_max_error_px=12.0, min_inliers=30, min_correspondences=30)
    est, keep = localize_on_neighbours(kp, wrong, src, 4, cam, pnp)
    assert keep.tolist() == [False, True, True, True]
    dt, dr = pose_error(est.pose, pose)
    assert dt < 1e-4 and dr < 1e-3
    med = neighbour_medians(np.arange(6.0), np.array([0, 0, 1, 1, 1, 1]), 3)
    assert med[0] == 0.5 and med[1] == 3.5 and np.isinf(med[2])


def test_a_shared_camera_offset_comes_back_as_one_offset(demo_dataset, tmp_path):
    """Every reference recorded with the same camera-from-sensor error: refine-poses --shared-offset
    recovers the one offset, and every pose with it."""
    from limloc.synthetic import write_offset_dataset

    ds, error = write_offset_dataset(demo_dataset, tmp_path / "ds", 0.03, 1.0, seed=3)
    r = cli("refine-poses", ds, tmp_path / "out", "--quiet", "--shared-offset", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "camera-from-sensor offset" in r.stdout
    report = json.loads((tmp_path / "out" / "pose_refinement.json").read_text())
    assert report["mode"] == "offset" and report["converged"] and report["failed"] == 0
    [offset] = report["offsets"]
    assert offset["images"] == 26 and offset["inliers"] > 1000 and not offset.get("reverted")
    assert offset["inliers"] / offset["pooled"] > RefineConfig().min_offset_share, offset
    dt, dr = pose_error(Pose.from_matrix(np.array(offset["cam_from_sensor"])), error.inverse())
    assert dt < 0.001 and dr < 0.02, (dt, dr)
    truth = true_poses(demo_dataset)
    for v in load_dataset(tmp_path / "out").references:
        dt, dr = pose_error(v.pose, truth[v.name])
        assert dt < 0.002 and dr < 0.05, (v.name, dt, dr)
    # One offset moves every image alike.
    moved = {round(e["dr_deg"], 6) for e in report["images"].values()}
    assert len(moved) == 1 and abs(moved.pop() - 1.0) < 0.05


def test_images_off_each_their_own_way_are_not_one_offset(demo_dataset, tmp_path):
    """Every reference off by its own 3 cm / 1 deg: no shared offset explains the matches, so
    --shared-offset keeps the recorded poses and says why (rather than a confident small offset)."""
    names = [v.name for v in load_dataset(demo_dataset).references]
    ds = write_perturbed_dataset(demo_dataset, tmp_path / "ds", {n: (0.03, 1.0) for n in names})
    r = cli("refine-poses", ds, tmp_path / "out", "--quiet", "--shared-offset", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "kept its recorded poses" in r.stdout and "not off by one shared offset" in r.stdout, r.stdout
    report = json.loads((tmp_path / "out" / "pose_refinement.json").read_text())
    [offset] = report["offsets"]
    assert "cam_from_sensor" not in offset and offset["inliers"] / offset["pooled"] < RefineConfig().min_offset_share
    assert report["failed"] == len(names) and not report["converged"]
    recorded = {v.name: v.pose for v in load_dataset(ds).references}
    for v in load_dataset(tmp_path / "out").references:
        np.testing.assert_allclose(v.pose.matrix(), recorded[v.name].matrix(), atol=1e-12)  # as written


def test_refine_config_checks():
    from limloc.errors import LimlocError
    from limloc.pose_refine import RefineConfig

    with pytest.raises(LimlocError, match="mode must be one of poses, offset"):
        RefineConfig(mode="rig")
    with pytest.raises(LimlocError, match="offset_images must be >= 2"):
        RefineConfig(offset_images=1)


def test_lifts_on_worker_processes_equal_the_sequential_ones(demo_dataset):
    """refine-poses --workers N lifts through the build's process pool: the same points and normals."""
    from limloc.pose_refine import Lifter
    from limloc.stages import BuildConfig, resolve_spacing

    ds = load_dataset(demo_dataset)
    views = list(ds.references)[:3]
    spacing = resolve_spacing(ds.cloud.xyz, BuildConfig().virtual_image)
    with Lifter(ds.cloud.xyz, BuildConfig(), spacing, 1, normals=True) as one, \
            Lifter(ds.cloud.xyz, BuildConfig(), spacing, 2, normals=True) as two:
        a, b = one(views), two(views)
        # A re-lift with the features already extracted, at a moved pose.
        from dataclasses import replace

        from limloc.synthetic import perturb_pose

        moved = [replace(views[0], pose=perturb_pose(views[0].pose, 0.01, 0.3))]
        feats = {views[0].name: a[views[0].name].features}
        a2, b2 = one(moved, feats), two(moved, feats)
    for x, y in ((a, b), (a2, b2)):
        assert list(x) == list(y)
        for n in x:
            np.testing.assert_array_equal(x[n].features.keypoints, y[n].features.keypoints)
            np.testing.assert_array_equal(x[n].xyz, y[n].xyz)
            np.testing.assert_array_equal(x[n].normals, y[n].normals)
    assert np.isfinite(a[views[0].name].normals).all(axis=1).mean() > 0.5
    assert not np.array_equal(a2[views[0].name].xyz, a[views[0].name].xyz, equal_nan=True)


def test_rounds_on_threads_give_the_one_thread_poses(demo_dataset, tmp_path):
    """With --workers N each round's PnP runs on N threads and its pairs are matched on them: the
    poses, inliers, failures and history are those of the one-thread run."""
    from limloc.pose_refine import RefineConfig, refine_poses
    from limloc.stages import BuildConfig, resolve_spacing

    ds = load_dataset(write_perturbed_dataset(demo_dataset, tmp_path / "ds", PERTURBED))
    views = [v for v in ds.references if v.name <= "ref_012.jpg"]
    spacing = resolve_spacing(ds.cloud.xyz, BuildConfig().virtual_image)
    config = RefineConfig(max_rounds=2, neighbors=4)
    one, two = (refine_poses(views, ds.cloud.xyz, BuildConfig(), config, spacing, workers=w) for w in (1, 2))
    assert list(one.poses) == list(two.poses)
    for n in one.poses:
        np.testing.assert_array_equal(one.poses[n].matrix(), two.poses[n].matrix())
    assert (one.inliers, one.failed, one.history) == (two.inliers, two.failed, two.history)
    # The rounds did something: the perturbed image moved.
    assert one.moved["ref_004.jpg"]["dt_m"] > 0.005


def test_the_build_takes_the_lifts_made_at_the_refined_poses(demo_dataset, tmp_path):
    """build_map(lifted=Refinement.results) gives the map a build lifting every image again gives,
    without lifting them; lifts made under another config are not taken."""
    from dataclasses import replace

    from limloc.build import build_map
    from limloc.pose_refine import refine_poses
    from limloc.stages import BuildConfig, resolve_config

    ds = load_dataset(write_perturbed_dataset(demo_dataset, tmp_path / "ds", PERTURBED))
    names = [v.name for v in ds.references if v.name <= "ref_012.jpg"]
    views = [ds.reference(n) for n in names]
    resolved, spacing, _ = resolve_config(BuildConfig(), ds.cloud.xyz)
    ref = refine_poses(views, ds.cloud.xyz, resolved, RefineConfig(max_rounds=2, neighbors=4), spacing,
                       workers=2, with_ground_truth=True, keep_results=True)
    assert len(ref.results) == len(names) and ref.moved["ref_004.jpg"]["dt_m"] > 0.005
    refined = replace(ds, references=tuple(replace(v, pose=ref.poses.get(v.name, v.pose)) for v in ds.references))
    given = build_map(refined, tmp_path / "given", BuildConfig(), progress=False, names=names, lifted=ref.results)
    fresh = build_map(refined, tmp_path / "fresh", BuildConfig(), progress=False, names=names)
    assert given["run"]["lifted_before"] == len(names) and given["run"]["computed"] == 0
    assert fresh["run"]["lifted_before"] == 0 and fresh["run"]["computed"] == len(names)
    for f in ("sfm/cameras.bin", "sfm/images.bin", "sfm/points3D.bin", "features.h5"):
        assert (tmp_path / "given" / f).read_bytes() == (tmp_path / "fresh" / f).read_bytes(), f
    for n in names:
        a, b = given["images"][n], fresh["images"][n]
        assert {k: v for k, v in a.items() if k not in ("seconds", "timings")} == \
            {k: v for k, v in b.items() if k not in ("seconds", "timings")}
    assert given["lift_error_m"] == fresh["lift_error_m"] and given["visibility"] == fresh["visibility"]
    # Lifts made with another config are another build's: lifted again.
    other = replace(BuildConfig(), lift=replace(BuildConfig().lift, max_px=BuildConfig().lift.max_px + 1))
    s = build_map(refined, tmp_path / "other", other, progress=False, names=names[:2], lifted=ref.results)
    assert s["run"]["lifted_before"] == 0 and s["run"]["computed"] == 2


def test_pnp_results_are_remembered_until_a_neighbour_is_lifted_again(demo_dataset, tmp_path, monkeypatch):
    """A round takes the PnP of an image on neighbours that were not lifted again from the last
    round (the same correspondences and seeded RANSAC): the poses, inliers, failures and moves are
    those of running every PnP, with fewer runs."""
    from limloc import pose_refine
    from limloc.pose_refine import refine_poses
    from limloc.stages import BuildConfig, resolve_spacing

    ds = load_dataset(write_perturbed_dataset(demo_dataset, tmp_path / "ds", PERTURBED))
    views = [v for v in ds.references if v.name <= "ref_012.jpg"]
    spacing = resolve_spacing(ds.cloud.xyz, BuildConfig().virtual_image)
    config = RefineConfig(max_rounds=3, neighbors=4)
    kept = refine_poses(views, ds.cloud.xyz, BuildConfig(), config, spacing)
    with monkeypatch.context() as m:  # every PnP run again (localize_on_neighbours' own estimate)
        m.setattr(pose_refine._PnPMemo, "estimator", lambda self, name, near, camera: None)
        every = refine_poses(views, ds.cloud.xyz, BuildConfig(), config, spacing)
    for n in kept.poses:
        np.testing.assert_array_equal(kept.poses[n].matrix(), every.poses[n].matrix())
    assert (kept.inliers, kept.failed, kept.moved) == (every.inliers, every.failed, every.moved)
    assert [h["moved"] for h in kept.history] == [h["moved"] for h in every.history]
    # The first round takes only an image's final PnP when it is on one neighbour, whose candidate
    # it is; later rounds the PnP on neighbours that were not lifted again.
    assert len(kept.history) >= 2 and kept.history[0]["pnp_reused"] <= len(views)
    later = kept.history[1:]
    assert sum(h["pnp_reused"] for h in later) > sum(h["pnp_runs"] for h in later)
    assert all(h["pnp_runs"] + h["pnp_reused"] >= len(views) for h in kept.history)
