"""The viewer over a map's QA (`limloc view DATASET --map MAP --qa QA`): frustums coloured by each
reference's score, the worst references as buttons that select them, the selected reference's
residual arrows on its inspector image; all read from what `limloc qa` wrote."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

viewer = pytest.importorskip("limloc_viewer.app")
from limloc_viewer import draw  # noqa: E402
from limloc_viewer.model import ViewerModel  # noqa: E402
from limloc_viewer.page import wait_until  # noqa: E402

from limloc.errors import LimlocError  # noqa: E402
from limloc.qa import read_residuals  # noqa: E402

# Three of the 26 demo references registered 2-5 cm / 0.5-2 degrees off (as in tests/test_qa.py).
PERTURBED = {"ref_004.jpg": (0.02, 0.5), "ref_012.jpg": (0.05, 2.0), "ref_019.jpg": (0.03, 1.0)}


@pytest.fixture(scope="module")
def qa_run(demo_dataset, tmp_path_factory):
    from limloc.build import build_map
    from limloc.dataset import load_dataset
    from limloc.qa import run_qa
    from limloc.synthetic import write_perturbed_dataset

    root = tmp_path_factory.mktemp("viewer-qa")
    ds = write_perturbed_dataset(demo_dataset, root / "ds", PERTURBED)
    build_map(load_dataset(ds), root / "map", progress=False)
    report = run_qa(root / "map", ds, root / "qa")
    return ds, root / "map", root / "qa", report


@pytest.fixture(scope="module")
def app(qa_run, tmp_path_factory, free_port):
    ds, map_dir, qa_dir, _ = qa_run
    a = viewer.ViewerApp(ds, map_dir=map_dir, qa_dir=qa_dir, port=free_port(), prepare=False,
                         cache_dir=tmp_path_factory.mktemp("viewer-qa-cache"))
    yield a
    a.stop()


def test_frustums_take_the_colour_of_their_score(app, qa_run):
    report = qa_run[3]
    app.gui.qa_colour.value = True
    app.sync()
    selected = app.state.view.name
    for name, e in report["images"].items():
        if name == selected:
            assert app.state.colors[name] == draw.SELECTED
            continue
        c = app.state.colors[name]
        assert c == draw.qa_color(e["consistency_px"]) and tuple(app._frustums[name].color) == c, name
        # The perturbed references several pixels off: orange to red; the rest (a fraction of a pixel): green.
        assert (c[1] < 140) == (name in PERTURBED), (name, c, e["consistency_px"])
    app.gui.qa_colour.value = False
    app.sync()
    assert all(app.state.colors[n] in (draw.KEPT, draw.REMOVED) for n in report["images"] if n != selected)
    app.gui.qa_colour.value = True
    app.sync()


def test_worst_list_and_the_selected_references_scores(app, qa_run):
    report = qa_run[3]
    names = [n for n, _ in app.gui.qa_worst]
    assert names == report["worst"][: viewer.QA_WORST]
    assert set(names[:3]) == set(PERTURBED)
    worst = report["worst"][0]
    app.select_reference(worst)
    app.sync()
    e = report["images"][worst]
    md = app.gui.qa_info.content
    assert f"rank 1 of {len(report['worst'])}" in md and f"{e['consistency_px']:.2f} px" in md
    assert f"{e['pairs']} / {e['matches']}" in md


def test_residual_arrows_are_the_ones_qa_wrote(app, qa_run):
    _, _, qa_dir, report = qa_run
    worst = report["worst"][0]
    app.select_reference(worst)
    app.gui.qa_arrows.value = False
    app.sync()
    plain = np.asarray(app.gui.panel.image).copy()
    app.gui.qa_arrows.value = True
    app.sync()
    with_arrows = np.asarray(app.gui.panel.image)
    k, d, r = read_residuals(qa_dir / "residuals.npz")[worst]
    held = app.model.qa_arrows[worst]
    np.testing.assert_array_equal(held[0], k)
    np.testing.assert_array_equal(held[1], d)
    assert len(k) >= report["images"][worst]["matches"]
    changed = np.argwhere((with_arrows != plain).any(axis=2))[:, ::-1].astype(np.float64)  # (x, y)
    assert len(changed) > len(k)
    # Every changed pixel lies on a drawn arrow: keypoint -> keypoint + scale * vector (panel pixels).
    scale = app.state.layers[1].scale
    grow = draw.residual_arrow_scale(r)
    pick = np.linspace(0, len(k) - 1, min(len(k), draw.QA_ARROWS)).astype(int)
    a = (k[pick] + 0.5) * scale - 0.5
    b = (k[pick] + grow * d[pick] + 0.5) * scale - 0.5
    ab = b - a
    t = np.clip(((changed[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-9)[None], 0, 1)
    dist = np.linalg.norm(changed[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1)
    # A head's strokes are a quarter of its arrow long, to either side of its tip.
    reach = 0.25 * np.linalg.norm(ab, axis=1)[None] + 2.0
    assert (dist <= reach).any(axis=1).all()


@pytest.mark.browser
def test_a_worst_button_selects_its_reference(browser, app, qa_run):
    from limloc_viewer import page as viewer_page

    report = qa_run[3]
    app.select_reference(report["worst"][-1])
    app.sync()
    pg = viewer_page.open_page(browser, app.url)
    try:
        pg.get_by_role("button", name=f"2. {report['worst'][1]}:", exact=False).click()
        wait_until(lambda: app.gui.reference.value == report["worst"][1], 30, "the clicked reference to be selected")
        app.sync()
        wait_until(lambda: "rank 2 of" in app.gui.qa_info.content, 30, "its QA entry")
    finally:
        pg.context.close()


def test_a_qa_that_is_not_the_maps_is_refused(qa_run, tmp_path):
    ds, map_dir, qa_dir, report = qa_run
    bad = tmp_path / "qa"
    shutil.copytree(qa_dir, bad)
    q = json.loads((bad / "qa.json").read_text())
    del q["images"]["ref_000.jpg"]
    q["worst"].remove("ref_000.jpg")
    (bad / "qa.json").write_text(json.dumps(q))
    with pytest.raises(LimlocError, match="does not score the map's 'ref_000.jpg'"):
        ViewerModel(ds, map_dir, cache_dir=tmp_path / "cache", qa_dir=bad)
    shutil.copy(qa_dir / "qa.json", bad / "qa.json")
    (bad / "residuals.npz").write_bytes((qa_dir / "residuals.npz").read_bytes()[:200])
    with pytest.raises(LimlocError, match="residuals.npz: unreadable residual arrows"):
        ViewerModel(ds, map_dir, cache_dir=tmp_path / "cache", qa_dir=bad)
    with pytest.raises(LimlocError, match="--qa needs --map"):
        ViewerModel(ds, None, cache_dir=tmp_path / "cache", qa_dir=qa_dir)
    # From the command: one line, exit 2, before any server starts.
    r = subprocess.run([sys.executable, "-m", "limloc.cli", "view", str(ds), "--map", str(map_dir), "--qa", str(bad),
                        "--port", "0"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "unreadable residual arrows" in r.stderr, r.stderr
