"""Map QA without ground truth (limloc.qa, `limloc qa`): reference images whose poses disagree with
the cloud come out worst, on the demo scene with known registration errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from limloc.camera import Camera, pose_error
from limloc.qa import lower_median, read_residuals, verify_without_poses, worst_order
from limloc.synthetic import look_at, perturb_pose, write_perturbed_dataset

# Three of the 26 references, 2-5 cm and 0.5-2 degrees off (the sizes of real registration errors).
PERTURBED = {"ref_004.jpg": (0.02, 0.5), "ref_012.jpg": (0.05, 2.0), "ref_019.jpg": (0.03, 1.0)}


def cli(*args):
    return subprocess.run([sys.executable, "-m", "limloc.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def perturbed(demo_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("qa")
    ds = write_perturbed_dataset(demo_dataset, root / "ds", PERTURBED)
    r = cli("build-map", ds, root / "map", "--quiet")
    assert r.returncode == 0, r.stderr
    r = cli("qa", root / "map", ds, root / "qa", "--quiet", "--rerun", root / "qa.rrd")
    assert r.returncode == 0, r.stderr
    return root, json.loads((root / "qa" / "qa.json").read_text()), r.stdout


def test_perturbed_references_rank_worst(perturbed):
    _, qa, stdout = perturbed
    assert set(qa["worst"][:3]) == set(PERTURBED), qa["worst"][:5]
    img = qa["images"]
    # Exact geometry: the others agree to a fraction of a pixel; the perturbed ones by several.
    third = img[qa["worst"][2]]["consistency_px"]
    fourth = img[qa["worst"][3]]["consistency_px"]
    assert third > 3.0 and fourth < 1.0 and third > 10 * fourth
    # The largest error scores worst.
    assert qa["worst"][0] == "ref_012.jpg"
    for n in PERTURBED:
        assert img[n]["consistency_m"] > 0.01 > img[qa["worst"][3]]["consistency_m"]
    assert "worst: ref_012.jpg" in stdout


def test_qa_files_and_schema(perturbed):
    root, qa, _ = perturbed
    out = root / "qa"
    stats = json.loads((root / "map" / "stats.json").read_text())
    for f in ("qa.json", "qa.md", "consistency.png", "residuals.npz"):
        assert (out / f).stat().st_size > 0
    # The residual arrows of every scored image, at least one per counted match of it.
    arrows = read_residuals(out / "residuals.npz")
    assert set(arrows) == set(qa["images"])
    for n, (k, d, r) in arrows.items():
        assert len(k) >= qa["images"][n]["matches"] and np.allclose(r, np.linalg.norm(d, axis=1))
    for n in qa["worst"][: qa["config"]["worst"]]:
        assert (out / "worst" / f"{n}.png").stat().st_size > 0
    assert len(qa["images"]) == 26 and sorted(qa["worst"]) == sorted(qa["images"])
    for n, e in qa["images"].items():
        for k in ("consistency_px", "consistency_px_p90", "consistency_m", "pairs", "matches", "lift_ratio",
                  "keypoints", "lifted"):
            assert k in e, (n, k)
        assert e["pairs"] >= 1 and e["matches"] >= qa["config"]["min_matches"]
        # The demo has depth: the ground-truth lift error sits beside the GT-free score.
        assert e["ground_truth"]["count"] > 0
        # The build's own fate counts and depth-edge risk, as its stats.json has them.
        built = stats["images"][n]
        assert e["fates"] == built["fates"] and sum(e["fates"].values()) == e["keypoints"]
        assert e["depth_edge_risk"] == built["depth_edge_risk"]["ratio"]
        assert built["depth_edge_risk"]["count"] <= e["lifted"]
    # The demo's boxes and walls meet at depth edges: some lifted keypoints sit beside one, most do not.
    risks = [e["depth_edge_risk"] for e in qa["images"].values()]
    assert max(risks) > 0 and np.median(risks) < 0.5
    # Perturbed images lift onto the wrong surface points: their depth error says so too.
    gt = {n: e["ground_truth"]["lift_error_median_m"] for n, e in qa["images"].items()}
    assert min(gt[n] for n in PERTURBED) > max(v for n, v in gt.items() if n not in PERTURBED)
    for p in qa["pairs"]:
        assert set(p) >= {"images", "matches", "median_px", "p90_px", "median_m", "p90_m"}
    # Every counted pair of an unperturbed image with a perturbed one disagrees; unperturbed pairs agree.
    for p in qa["pairs"]:
        if p["matches"] < qa["config"]["min_matches"]:
            continue
        bad = any(n in PERTURBED for n in p["images"])
        assert (p["median_px"] > 2.0) == bad, p
    md = (out / "qa.md").read_text()
    assert md.index("ref_012.jpg") < md.index("ref_000.jpg") and "lift error vs depth" in md and "depth-edge risk" in md
    assert qa["score"].startswith("consistency_px")


def test_rerun_recording_carries_the_scores(perturbed):
    """The per-image scores on the image timeline (map order) and the residual arrows, read back
    with rerun's own reader."""
    import rerun as rr
    from test_rerun_log import read_rrd

    from limloc.mapio import load_map

    root, qa, _ = perturbed
    data = read_rrd(root / "qa.rrd")
    names = load_map(root / "map").names
    e = data["/metrics/image/consistency_px"]
    assert e["image"] == list(range(len(names)))
    np.testing.assert_allclose([v[0] for v in e["Scalars:scalars"]], [qa["images"][n]["consistency_px"] for n in names])
    worst = rr.escape_entity_path_part(qa["worst"][0])
    arrows = data[f"/world/refs/{worst}/image/residuals"]
    assert sum(len(v) for v in arrows["Arrows2D:vectors"]) >= qa["images"][qa["worst"][0]]["matches"]
    # The same arrows as the QA's file (the viewer's source).
    k, d, _ = read_residuals(root / "qa" / "residuals.npz")[qa["worst"][0]]
    np.testing.assert_allclose(np.concatenate(arrows["Arrows2D:vectors"]), d, atol=1e-5)


def test_map_and_dataset_that_do_not_belong_together(perturbed, tmp_path):
    from test_bad_input import make_tiny_dataset

    root, _, _ = perturbed
    tiny = make_tiny_dataset(tmp_path / "tiny")
    r = cli("qa", root / "map", tiny, tmp_path / "out", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "do not belong together" in lines[0] and str(root / "map") in lines[0]
    assert not (tmp_path / "out").exists()
    # The same names with other intrinsics.
    other = write_perturbed_dataset(root / "ds", tmp_path / "ds2", {})
    intr = json.loads((other / "reference" / "intrinsics.json").read_text())
    intr["ref_003.jpg"]["params"][0] += 5.0
    (other / "reference" / "intrinsics.json").write_text(json.dumps(intr))
    r = cli("qa", root / "map", other, tmp_path / "out2", "--quiet")
    assert r.returncode == 2 and "ref_003.jpg" in r.stderr and "do not belong together" in r.stderr
    assert not (tmp_path / "out2").exists()
    r = cli("qa", tmp_path / "nomap", root / "ds", tmp_path / "out3", "--quiet")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_perturb_pose_has_the_asked_size():
    p = look_at([1.0, 2.0, 1.5], [3.0, 3.0, 1.0])
    for dt, dr in ((0.02, 0.5), (0.05, 2.0)):
        q = perturb_pose(p, dt, dr, seed=3)
        t, r = pose_error(q, p)
        assert t == pytest.approx(dt, abs=1e-12) and r == pytest.approx(dr, abs=1e-9)


def test_verification_ignores_poses():
    """Matches of a static scene survive the essential-matrix check; random ones do not."""
    cam = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    rng = np.random.default_rng(0)
    xyz = np.array([3.0, 3.0, 1.2]) + rng.uniform(-0.8, 0.8, (300, 3))
    a, b = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 1.2]), look_at([1.4, 0.9, 1.6], [3.0, 3.0, 1.2])
    k0 = cam.project(a.transform(xyz))[0]
    k1 = cam.project(b.transform(xyz))[0]
    k1[:30] = rng.uniform(0, 480, (30, 2))
    ok = verify_without_poses(k0, k1, cam, cam, 2.0)
    assert ok[30:].mean() > 0.98 and ok[:30].mean() < 0.2


def test_lower_median_and_order():
    assert lower_median([]) is None and lower_median([3.0]) == 3.0
    assert lower_median([1.0, 9.0]) == 1.0 and lower_median([5.0, 1.0, 9.0]) == 5.0
    imgs = {"a": {"consistency_px": 1.0, "consistency_m": 0.1}, "b": {"consistency_px": None, "consistency_m": None},
            "c": {"consistency_px": 4.0, "consistency_m": 0.0}, "d": {"consistency_px": 1.0, "consistency_m": 0.3}}
    assert worst_order(imgs) == ["c", "d", "a", "b"]
