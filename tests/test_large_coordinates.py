"""Large coordinates: the demo scene moved 2,000 km (a projected or ECEF frame) gives the same map,
the same localized poses and the same QA scores as where it is, because the build and the PnP
compute relative to a local origin and write results back in the dataset's frame."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from limloc.camera import Pose
from limloc.cli import main
from limloc.geometry import local_origin, pose_in_local, pose_in_world
from limloc.localize import read_results
from limloc.synthetic import perturb_pose, write_shifted_dataset

SHIFT = np.array([2.0e6, 0.0, 0.0])


def test_local_origin_is_zero_near_the_origin_and_a_grid_point_far_away():
    pts = np.random.default_rng(0).uniform(-40, 40, (1000, 3))
    assert np.array_equal(local_origin(pts), np.zeros(3))
    assert np.array_equal(local_origin(pts + [2e6, -3.4e5, 120.0]), [2e6, -3.4e5, 0.0])
    pose = perturb_pose(Pose.identity(), 5.0, 30.0, seed=3)
    o = np.array([2e6, 1e5, 1e3])
    X = np.array([[2e6 + 1.0, 1e5 - 2.0, 1e3 + 0.5]])
    assert np.allclose(pose_in_local(pose, o).transform(X - o), pose.transform(X), atol=1e-8)
    back = pose_in_world(pose_in_local(pose, o), o)
    assert np.abs(back.t - pose.t).max() < 1e-9


def _points(sfm) -> dict:
    rec = pycolmap.Reconstruction(str(sfm))
    return {tuple(sorted((e.image_id, e.point2D_idx) for e in p.track.elements)): p.xyz
            for p in rec.points3D.values()}


@pytest.fixture(scope="module")
def both(demo_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("far")
    shifted = write_shifted_dataset(demo_dataset, root / "shifted", SHIFT)
    out = {"datasets": {"here": demo_dataset, "far": shifted}}
    for key, ds in (("here", demo_dataset), ("far", shifted)):
        m, loc = root / f"map_{key}", root / f"loc_{key}"
        assert main(["build-map", str(ds), str(m), "--quiet", "--workers", "2"]) == 0
        assert main(["localize", str(m), str(ds), str(loc), "--quiet"]) == 0
        out[key] = {"map": m, "results": read_results(loc / "results.txt")}
    return out


def test_the_same_map_2000_km_away(both):
    here, far = _points(both["here"]["map"] / "sfm"), _points(both["far"]["map"] / "sfm")
    assert set(here) == set(far) and len(here) > 10_000
    diff = max(np.linalg.norm(here[k] + SHIFT - far[k]) for k in here)
    assert diff < 1e-6
    stats = json.loads((both["far"]["map"] / "stats.json").read_text())
    assert stats["local_origin"] == SHIFT.tolist()
    assert json.loads((both["here"]["map"] / "stats.json").read_text())["local_origin"] == [0.0, 0.0, 0.0]


def test_the_same_poses_2000_km_away(both):
    here, far = both["here"]["results"], both["far"]["results"]
    assert set(here) == set(far) and len(here) == 10
    for n in here:
        assert np.linalg.norm(here[n].center + SHIFT - far[n].center) < 1e-6, n
        assert np.abs(here[n].R - far[n].R).max() < 1e-6, n


def test_the_same_qa_2000_km_away(both, tmp_path):
    scores = {}
    for key in ("here", "far"):
        out = tmp_path / f"qa_{key}"
        assert main(["qa", str(both[key]["map"]), str(both["datasets"][key]), str(out), "--quiet"]) == 0
        scores[key] = json.loads((out / "qa.json").read_text())
    here, far = scores["here"], scores["far"]
    assert here["worst"] == far["worst"]
    for name, entry in here["images"].items():
        for k in ("consistency_px", "consistency_m"):
            if entry[k] is not None:
                assert abs(entry[k] - far["images"][name][k]) < 1e-5, (name, k)


def test_the_viewer_shows_the_far_map_as_built(both, tmp_path):
    """The viewer works on the build's local frame: every reference reproduces its stats entry,
    what it draws is near zero (float32 keeps millimetres), and a localized query lands where
    the dataset's ground truth is."""
    model_mod = pytest.importorskip("limloc_viewer.model")
    from limloc.stages import image_counters

    m = model_mod.ViewerModel(both["datasets"]["far"], map_dir=both["far"]["map"], cache_dir=tmp_path / "cache")
    assert m.origin.tolist() == SHIFT.tolist()
    lo, hi = m.extent
    assert np.abs(m.xyz).max() < 100 and np.abs(lo).max() < 100 and np.abs(hi).max() < 100
    assert all(np.abs(v.pose.center).max() < 100 for v in m.refs.values())
    stats = json.loads((both["far"]["map"] / "stats.json").read_text())
    for name in sorted(m.refs)[:4]:
        rv = m.reference_view(name, m.map_config)
        entry = {k: v for k, v in stats["images"][name].items() if k not in ("seconds", "timings")}
        got = image_counters(rv.stages.result())
        # The build ran on two worker processes, whose BLAS may differ from this one's in the last bit.
        err, err_built = got.pop("lift_error_m"), entry.pop("lift_error_m")
        assert rv.as_built and got == entry, name
        assert err["count"] == err_built["count"] and err["median"] == pytest.approx(err_built["median"], rel=1e-9)
        hit = np.flatnonzero(rv.stages.lift.point_idx >= 0)[0]
        row, xyz = m.map_point(name, int(hit))
        assert np.abs(xyz).max() < 100 and np.abs(m.world(xyz) - m.localizer_map().xyz[row]).max() < 1e-9
    q = sorted(m.queries)[0]
    loc = m.localize(q)
    assert loc.pose is not None and loc.error[0] < 1.0  # cm, against the dataset's ground truth
    assert np.linalg.norm(loc.pose.center - m.queries[q].pose.center) < 0.01
    assert np.abs(loc.result.points3d).max() < 100
