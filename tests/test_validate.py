"""limloc validate: every error collected (not only the first), warnings for suspect data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from limloc import validate
from limloc.cli import main
from limloc.validate import Report, format_report, validate_dataset
from test_bad_input import REF0, edit_json, long_name, make_tiny_dataset, png_header_only, set_pose_text


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tinyv") / "ds")


@pytest.fixture
def ds(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "ds"))


def has(messages: list[str], *fragments: str) -> bool:
    return any(all(f in m for f in fragments) for m in messages)


def test_clean_dataset(pristine, capfd):
    r = validate_dataset(pristine)
    assert isinstance(r, Report) and r.ok
    assert r.errors == [] and r.warnings == []
    s = r.stats
    assert s["reference_images"] == 3 and s["query_images"] == 2 and s["query_ground_truth"] == 2
    assert s["cloud_points"] > 1000 and s["duplicate_points"] == 0
    assert s["frustum_points"]["min"] >= validate.MIN_FRUSTUM_POINTS
    assert s["visible_points"]["min"] >= validate.MIN_VISIBLE_POINTS
    json.dumps(r.to_json())
    assert main(["validate", str(pristine)]) == 0
    out, err = capfd.readouterr()
    assert "0 errors, 0 warnings" in out and err == ""
    assert main(["validate", str(pristine), "--json", "--no-visibility"]) == 0
    data = json.loads(capfd.readouterr().out)
    assert data["ok"] is True and data["stats"]["visible_points"] is None


def test_collects_every_error(ds, capfd):
    (ds / "reference/images/ref_001.jpg").unlink()
    cv2.imwrite(str(ds / "reference/images/ref_002.jpg"), np.zeros((10, 20, 3), np.uint8))
    edit_json(ds / "reference/intrinsics.json", lambda d: d[REF0].update(model="NOPE"))
    edit_json(ds / "query/extrinsics.json",
              lambda d: d["query_001.jpg"].update(world_from_cam=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    edit_json(ds / "query/extrinsics.json", lambda d: d.update(ghost=d["query_000.jpg"]))
    r = validate_dataset(ds)
    assert has(r.errors, "ref_001.jpg", "missing")
    assert has(r.errors, "ref_002.jpg", "image is 20x10 but intrinsics.json says 160x120")
    assert has(r.errors, "unknown camera model 'NOPE'")
    assert has(r.errors, "query_001.jpg", "not orthonormal")
    assert has(r.errors, "'ghost' has a pose but no intrinsics")
    assert len(r.errors) == 5, r.errors
    assert all("\n" not in m for m in r.errors + r.warnings)

    assert main(["validate", str(ds)]) == 2
    out, err = capfd.readouterr()
    assert out.count("\nerror: ") == 5
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "5 errors" in lines[0]
    assert main(["validate", str(ds), "--json"]) == 2
    data = json.loads(capfd.readouterr().out)
    assert data["ok"] is False and len(data["errors"]) == 5


def test_errors_are_capped_per_check(ds):
    edit_json(ds / "query/intrinsics.json", lambda d: d.update({f"gone_{i:02d}.jpg": d["query_000.jpg"] for i in range(30)}))
    edit_json(ds / "query/extrinsics.json", lambda d: d.update({f"gone_{i:02d}.jpg": d["query_000.jpg"] for i in range(30)}))
    r = validate_dataset(ds, max_per_check=5)
    missing = [m for m in r.errors if "is missing" in m]
    assert len(missing) == 5
    assert "... and 25 more image errors not listed" in r.errors


def test_warnings_only_exit_zero(ds, capfd):
    (ds / "query/extrinsics.json").unlink()
    # Query depth of the wrong size: ground truth only, so a warning.
    cv2.imwrite(str(ds / "query/depth/query_000.jpg.png"), np.full((12, 16), 2000, np.uint16))
    edit_json(ds / "query/intrinsics.json", lambda d: d["query_000.jpg"].update(params=[125.0, 125.0, 400.0, 60.0]))
    edit_json(ds / "query/intrinsics.json", lambda d: d["query_001.jpg"].update(params=[5.0, 5.0, 80.0, 60.0]))
    text = (ds / "reference/intrinsics.json").read_text()
    (ds / "reference/intrinsics.json").write_text(text.replace("{", '{"ref_001.jpg": {"model": "PINHOLE"}, ', 1))
    cv2.imwrite(str(ds / "reference/images/stray.png"), np.zeros((4, 4), np.uint8))
    r = validate_dataset(ds)
    assert r.errors == [], r.errors
    assert has(r.warnings, "2 of 2 query images have no ground-truth pose")
    assert has(r.warnings, "query_000.jpg.png", "depth map is 16x12 but the image is 160x120")
    assert has(r.warnings, "query_000.jpg", "principal point (400, 60) lies outside the 160x120 image")
    assert has(r.warnings, "query_001.jpg", "focal length 5 px is outside")
    assert has(r.warnings, "'ref_001.jpg' is listed more than once")
    assert has(r.warnings, "1 image files not listed", "stray.png")
    assert main(["validate", str(ds)]) == 0
    out, err = capfd.readouterr()
    assert "0 errors, 6 warnings" in out and err == ""


def test_reference_depth_size_is_an_error(ds):
    # build-map refuses a reference depth map of the wrong size, so validate must not pass it.
    cv2.imwrite(str(ds / "reference/depth/ref_001.jpg.png"), np.full((12, 16), 2000, np.uint16))
    (ds / "reference/depth/ref_002.jpg.png").write_bytes(b"junk")
    r = validate_dataset(ds)
    assert has(r.errors, "ref_001.jpg.png", "depth map is 16x12 but the image is 160x120")
    assert has(r.errors, "ref_002.jpg.png", "unreadable depth map")


def test_names_outside_the_dataset(ds):
    for f in ("intrinsics.json", "extrinsics.json"):
        edit_json(ds / "reference" / f, lambda d: d.update({"../query/images/query_000.jpg": d[REF0],
                                                           "/etc/hostname": d[REF0]}))
    r = validate_dataset(ds)
    assert has(r.errors, "'../query/images/query_000.jpg'", "relative path inside")
    assert has(r.errors, "'/etc/hostname'", "relative path inside")


def test_truncated_and_uniform_images(ds):
    p = ds / "reference/images/ref_001.jpg"
    p.write_bytes(p.read_bytes()[:1500])  # header intact, scan data cut
    cv2.imwrite(str(ds / "reference/images/ref_002.jpg"), np.full((120, 160, 3), 90, np.uint8))
    r = validate_dataset(ds)
    assert has(r.errors, "ref_001.jpg", "corrupt or truncated")
    assert has(r.warnings, "ref_002.jpg", "image is uniform")
    assert len(r.errors) == 1


def test_few_points_in_frustum_or_visible(ds, monkeypatch):
    monkeypatch.setattr(validate, "MIN_VISIBLE_POINTS", 10**9)
    r = validate_dataset(ds)
    assert sum("visible after hidden point removal" in w for w in r.warnings) == 3  # references only
    monkeypatch.setattr(validate, "MIN_FRUSTUM_POINTS", 10**9)
    r = validate_dataset(ds)
    assert sum("cloud points in the camera's frustum" in w for w in r.warnings) == 5
    assert r.errors == []


def test_never_raises_on_inputs_that_break_the_loaders(ds, capfd):
    """Inputs for which limloc.dataset has known bugs (tests/test_bad_input.py xfails) still give a report."""
    long_name(ds)
    (ds / "reference/images/ref_001.jpg").write_bytes(png_header_only(20000, 10000))
    set_pose_text(ds, "[[1, 0, 0, 1%s], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]" % ("0" * 400))
    text = (ds / "query/intrinsics.json").read_text()
    (ds / "query/intrinsics.json").write_text(text.replace("125.0", "1" + "0" * 400, 1))
    r = validate_dataset(ds)
    assert has(r.errors, "xxxx")
    assert has(r.errors, "ref_001.jpg")
    assert has(r.errors, f"extrinsics.json['{REF0}']")
    assert has(r.errors, "query/intrinsics.json")
    assert main(["validate", str(ds)]) == 2
    assert "Traceback" not in capfd.readouterr().err


def test_missing_dataset_and_cloud(tmp_path, ds, capfd):
    r = validate_dataset(tmp_path / "nope")
    assert r.errors == [f"{tmp_path / 'nope'}: dataset directory not found"]
    (ds / "pointcloud.ply").unlink()
    (ds / "reference/extrinsics.json").write_text("{")
    r = validate_dataset(ds)
    assert has(r.errors, "no pointcloud.ply") and has(r.errors, "extrinsics.json: malformed JSON")
    assert "cloud_points" not in r.stats
    assert "2 errors" in format_report(r)
