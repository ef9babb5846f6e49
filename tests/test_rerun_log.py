"""The rerun sink: entity tree and counts read back with rerun's own reader, atomic output,
up-front path checks, and no rerun import unless logging is asked for."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from collections import defaultdict
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from limloc.camera import COLMAP_PIXEL_OFFSET, Pose
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.fates import FATES, LIFTED_IDS, fate_counts
from limloc.rerun_log import RerunConfig, RerunLogger
from limloc.stages import BuildConfig, run_reference
from limloc.visibility import compute_visibility

# Small caps so that every cap is exercised on the demo scene.
CONFIG = RerunConfig(max_cloud_points=50_000, max_visible_points=3_000, max_lift_lines=50, max_inlier_points=40)
N_REFS = 2


def read_rrd(path) -> dict[str, dict[str, list]]:
    """{entity path: {column: [row values...]}} over every chunk of the file's recording."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream().to_chunks():
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if name in ("log_time", "log_tick") or name.startswith("rerun."):
                continue  # wall-clock and row ids: not what was logged
            out[chunk.entity_path][name].extend(rb.column(name).to_pylist())
    return out


def n_instances(rows: list) -> int:
    return sum(len(r) for r in rows if r is not None)


@pytest.fixture(scope="module")
def logged(demo_dataset, tmp_path_factory):
    ds = load_dataset(demo_dataset)
    cloud = ds.cloud
    xyz = cloud.xyz
    config = BuildConfig()
    out = tmp_path_factory.mktemp("rerun") / "build.rrd"
    refs = []
    with RerunLogger.open(out, config=CONFIG) as log:
        log.log_cloud(xyz, cloud.rgb)
        for i, view in enumerate(ds.references[:N_REFS]):
            st = run_reference(view, xyz, config, with_ground_truth=False)
            r, vis = st.result(), st.visibility
            if i == 0:  # the image as an array (JPEG-encoded here)
                log.log_reference(i, view, r, xyz[vis.visible_idx], st.vimg.depth, view.load_image())
            else:  # build_map's hook; the JPEG file goes as-is
                log.on_build_result(i, view, r, st)
            refs.append((view, r, vis))
        queries = []
        for j, q in enumerate(ds.queries[:2]):
            vis = compute_visibility(xyz, q.camera, q.pose, config.visibility)
            p3 = xyz[vis.visible_idx[:: max(1, len(vis.visible_idx) // 60)]]
            uv, _ = q.camera.project(q.pose.transform(p3))
            if j == 0:
                est = Pose(q.pose.R, q.pose.t + [0.05, 0.0, 0.0])
                log.log_query(j, q, est, q.pose, uv, p3)
            else:  # the localize hook, from a result without a pose
                est = None
                log.log_query_result(j, q, SimpleNamespace(pose=None, inliers=len(p3), inlier_points2d=uv,
                                                           inlier_points3d=p3))
            queries.append((q, est, len(p3)))
    return out, read_rrd(out), refs, queries, cloud


def test_file_is_complete_and_alone(logged):
    out, data, *_ = logged
    assert out.is_file()
    assert [p.name for p in out.parent.iterdir()] == [out.name]  # no partial sibling left
    from rerun.chunk import RrdReader

    assert RrdReader(out).blueprints(), "the default blueprint is in the file"


def test_cloud(logged):
    _, data, _, _, cloud = logged
    e = data["/world/cloud"]
    assert n_instances(e["Points3D:positions"]) == min(len(cloud), CONFIG.max_cloud_points)
    assert n_instances(e["Points3D:colors"]) == min(len(cloud), CONFIG.max_cloud_points)


def test_reference_entities_and_counts(logged):
    _, data, refs, _, _ = logged
    for view, r, vis in refs:
        ent = f"/world/refs/{view.name}"
        for sub in ("", "/image", "/image/virtual_image", "/image/keypoints", "/visible"):
            assert ent + sub in data, ent + sub
        tr = data[ent]["Transform3D:translation"]
        np.testing.assert_allclose(tr[0][0], view.pose.t, atol=1e-5)
        K = np.array(data[ent + "/image"]["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(K[:2, 2], view.camera.K()[:2, 2] + COLMAP_PIXEL_OFFSET, atol=1e-4)
        assert data[ent + "/image"]["EncodedImage:media_type"][0] == ["image/jpeg"]

        kp = data[ent + "/image/keypoints"]
        assert n_instances(kp["Points2D:positions"]) == len(r.point_idx)
        np.testing.assert_allclose(np.array(kp["Points2D:positions"][0]),
                                   r.features.keypoints + COLMAP_PIXEL_OFFSET, atol=1e-4)
        classes = np.array(kp["Points2D:class_ids"][0])
        np.testing.assert_array_equal(classes, r.fates)
        assert np.isin(classes, LIFTED_IDS).sum() == r.lifted
        assert fate_counts(classes) == r.fate_counts

        assert len(vis.visible_idx) == r.visible_points
        assert n_instances(data[ent + "/visible"]["Points3D:positions"]) == min(r.visible_points,
                                                                                CONFIG.max_visible_points)
        lines = data[f"/world/lifts/{view.name}"]["LineStrips3D:strips"]
        assert n_instances(lines) == min(r.lifted, CONFIG.max_lift_lines)

        depth = data[ent + "/image/virtual_image"]
        fmt = depth["DepthImage:format"][0][0]
        assert (fmt["width"], fmt["height"]) == view.camera.size


def test_visible_points_are_in_the_camera_frame(logged):
    _, data, refs, _, cloud = logged
    view, _, vis = refs[0]
    pts = np.array(data[f"/world/refs/{view.name}/visible"]["Points3D:positions"][0])
    cam = view.pose.transform(cloud.xyz[vis.visible_idx]).astype(np.float32)
    # Every logged point is one of the visible points, expressed in the camera frame.
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(cam).query(pts)
    assert dist.max() < 1e-4


def test_image_timeline_scalars(logged):
    _, data, refs, _, _ = logged
    e = data["/metrics/image/lift_ratio"]
    assert e["image"] == list(range(N_REFS))
    np.testing.assert_allclose([v[0] for v in e["Scalars:scalars"]], [r.lift_ratio for _, r, _ in refs])
    vp = data["/metrics/image/visible_points"]["Scalars:scalars"]
    assert [int(v[0]) for v in vp] == [r.visible_points for _, r, _ in refs]
    assert len(data["/metrics/image/seconds"]["Scalars:scalars"]) == N_REFS
    # The build's depth-edge risk, as stats.json has it (count over lifted).
    risk = [v[0] for v in data["/metrics/image/depth_edge_risk"]["Scalars:scalars"]]
    np.testing.assert_allclose(risk, [r.edge_risk.sum() / r.lifted for _, r, _ in refs])


def test_queries(logged):
    _, data, _, queries, _ = logged
    (q0, est, n0), (q1, _, n1) = queries
    base = f"/world/queries/{q0.name}"
    for sub in ("/estimate", "/estimate/image", "/gt", "/gt/image", "/inliers", "/estimate/image/inliers"):
        assert base + sub in data, base + sub
    assert n_instances(data[base + "/inliers"]["Points3D:positions"]) == min(n0, CONFIG.max_inlier_points)
    assert "EncodedImage:blob" in data[base + "/estimate/image"]
    # Not localized: no estimate, the image goes with the ground truth.
    b1 = f"/world/queries/{q1.name}"
    assert b1 + "/estimate" not in data and "EncodedImage:blob" in data[b1 + "/gt/image"]
    et = data["/metrics/query/error_t"]
    assert et["query"] == [0]  # only the localized query has an error
    np.testing.assert_allclose(et["Scalars:scalars"][0][0], 0.05, atol=1e-6)
    assert data["/metrics/query/inliers"]["query"] == [0, 1]
    # Query rows carry no image index (time is reset between the two timelines).
    assert all(v is None for v in data["/metrics/query/inliers"].get("image", [None]))


def test_fate_classes_are_the_fate_table(logged):
    """The annotation context is limloc.fates: one class per fate, labelled by its key, its colour."""
    _, data, *_ = logged
    ctx = data["/world"]["AnnotationContext:context"][0][0]
    got = {c["class_id"]: (c["class_description"]["info"]["label"], c["class_description"]["info"]["color"])
           for c in ctx}
    want = {f.id: (f.key, int.from_bytes(bytes([*f.color, 255]), "big")) for f in FATES}
    assert got == want


def test_bad_paths_fail_before_any_work(tmp_path):
    with pytest.raises(LimlocError, match="does not exist"):
        RerunLogger.open(tmp_path / "missing" / "x.rrd")
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(LimlocError, match="does not exist"):
        RerunLogger.open(blocker / "x.rrd")
    with pytest.raises(LimlocError, match=r"\.rrd"):
        RerunLogger.open(tmp_path / "x.txt")
    (tmp_path / "d.rrd").mkdir()
    with pytest.raises(LimlocError, match="directory"):
        RerunLogger.open(tmp_path / "d.rrd")
    with pytest.raises(LimlocError, match="path or serve"):
        RerunLogger.open()
    (tmp_path / "old.rrd").write_bytes(b"old")
    with pytest.raises(LimlocError, match="exists"):
        RerunLogger.open(tmp_path / "old.rrd", overwrite=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.rrd", "file", "old.rrd"]


def test_unwritable_directory(tmp_path):
    if os.geteuid() == 0:
        # Root writes through permission bits; sysfs refuses new files to everyone.
        target = "/sys"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        target = ro
    try:
        before = sorted(os.listdir(target))
        with pytest.raises(LimlocError, match="cannot write"):
            RerunLogger.open(os.path.join(target, "x.rrd"))
        assert sorted(os.listdir(target)) == before
    finally:
        if target != "/sys":
            os.chmod(target, 0o755)


def test_abort_leaves_nothing_and_keeps_old_file(tmp_path):
    out = tmp_path / "run.rrd"
    out.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with RerunLogger.open(out, config=CONFIG) as log:
            log.log_cloud(np.random.default_rng(0).random((100, 3)))
            raise RuntimeError("stage failed")
    assert out.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"]
    log = RerunLogger.open(out)
    log.log_cloud(np.zeros((4, 3)))
    assert out.read_bytes() == b"old"  # replaced only when complete
    log.close()
    assert n_instances(read_rrd(out)["/world/cloud"]["Points3D:positions"]) == 4


def test_escaped_names(tmp_path, demo_dataset):
    ds = load_dataset(demo_dataset)
    q = ds.queries[0]
    q = replace(q, name="seq 1/" + q.name)
    out = tmp_path / "q.rrd"
    with RerunLogger.open(out) as log:
        log.log_query(0, q, None, q.pose)
    import rerun as rr

    paths = set(read_rrd(out))
    assert f"/world/queries/{rr.escape_entity_path_part(q.name)}/gt" in paths


def test_serve_on_loopback():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = RerunLogger.open(serve=True, config=RerunConfig(port=port))
    try:
        assert "127.0.0.1" in log.serve_uri and str(port) in log.serve_uri
        log.log_cloud(np.zeros((4, 3)))
    finally:
        assert log.close() is None


def test_no_rerun_import_unless_asked():
    code = ("import sys, limloc, limloc.build, limloc.rerun_log, limloc.localize, limloc.cli\n"
            "limloc.cli.build_parser()\n"
            "print(sorted(m for m in sys.modules if m == 'rerun' or m.startswith(('rerun.', 'rerun_bindings'))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_localize_cli_records_queries(demo_dataset, tmp_path):
    """`limloc localize --rerun` writes one query entity per query, with inlier points."""
    from limloc.cli import main

    m = tmp_path / "map"
    assert main(["build-map", str(demo_dataset), str(m), "--max-keypoints", "600", "--quiet"]) == 0
    rrd = tmp_path / "loc.rrd"
    assert main(["localize", str(m), str(demo_dataset), str(tmp_path / "loc"), "--max-queries", "2",
                 "--rerun", str(rrd)]) == 0
    assert rrd.is_file()
    printed = subprocess.run([sys.executable, "-m", "rerun", "rrd", "print", str(rrd)], capture_output=True, text=True)
    text = printed.stdout + printed.stderr
    for q in ("query_000", "query_001"):
        assert q in text
    assert "inliers" in text
    assert main(["localize", str(m), str(demo_dataset), str(tmp_path / "x"), "--rerun", "/nonexistent/dir/a.rrd"]) == 2
    assert not (tmp_path / "x").exists()


def test_evaluate_cli_records_build_and_queries(demo_dataset, tmp_path):
    """`limloc evaluate --rerun` records the LiM-Loc map's references and its queries."""
    from limloc.cli import main

    rrd = tmp_path / "eval.rrd"
    assert main(["evaluate", str(demo_dataset), str(tmp_path / "ev"), "--methods", "limloc", "--max-queries", "2",
                 "--reference-every", "6", "--rerun", str(rrd)]) == 0
    text = subprocess.run([sys.executable, "-m", "rerun", "rrd", "print", str(rrd)], capture_output=True, text=True)
    text = text.stdout + text.stderr
    assert "world/cloud" in text and "query_000" in text and "query_001" in text
    assert "ref_000" in text and "ref_006" in text
    assert main(["evaluate", str(demo_dataset), str(tmp_path / "x"), "--rerun", "/nonexistent/dir/a.rrd"]) == 2
    assert not (tmp_path / "x").exists()


def test_build_fates_in_stats_equal_the_logged_fates(demo_dataset, tmp_path):
    """A build with the rerun hook: per image, the fate counts in stats.json are the logged class ids."""
    from limloc.build import build_map

    ds = load_dataset(demo_dataset)
    names = [v.name for v in ds.references[:3]]
    path = tmp_path / "build.rrd"
    with RerunLogger.open(path, config=CONFIG) as log:
        log.log_cloud(ds.cloud.xyz, ds.cloud.rgb)
        stats = build_map(ds, tmp_path / "map", BuildConfig(), progress=False, names=names,
                          on_result=log.on_build_result)
    data = read_rrd(path)
    for n in names:
        classes = np.array(data[f"/world/refs/{n}/image/keypoints"]["Points2D:class_ids"][0])
        assert fate_counts(classes) == stats["images"][n]["fates"]
