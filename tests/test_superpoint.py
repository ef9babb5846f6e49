"""SuperPoint + LightGlue from user-supplied weight files (the learned extra).

No SuperPoint weights ship with any package here and nothing is downloaded, so these tests write
randomly initialised weights in the published layouts (``superpoint_v1.pth``: ``conv1a`` ...
``convDb``; ``superpoint_lightglue.pth``: layers named ``self_attn.i`` / ``cross_attn.i``) and
check what does not depend on training: loading (and refusing foreign files), the detector's
pixel convention (the depth-to-space layout, the descriptor sampling grid, shift equivariance),
and the CLI path from build-map through localize with the files recorded in the map.
Skipped, with the reason, unless ``make test-learned`` has installed the extra.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from limloc.errors import LimlocError
from limloc.learned import missing_packages

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "assets" / "demo_scene"
MISSING = missing_packages()
pytestmark = pytest.mark.skipif(
    bool(MISSING), reason=f"learned extra not installed (missing {', '.join(MISSING)}): run `make test-learned`"
)


def demo_gray(name: str = "ref_003.jpg") -> np.ndarray:
    import cv2

    img = cv2.imread(str(DEMO / "reference" / "images" / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None
    return img


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> tuple[Path, Path]:
    """Random SuperPoint and SuperPoint-LightGlue weights, saved in the published layouts."""
    import torch
    from kornia.feature import LightGlue

    from limloc.learned import GLUE_ARCH
    from limloc.superpoint import SuperPointNet

    d = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    torch.save(SuperPointNet().state_dict(), d / "superpoint_v1.pth")
    arch = GLUE_ARCH["superpoint"]
    state = LightGlue(features=None, **arch).state_dict()
    renamed = {}
    for k, v in state.items():
        for i in range(arch["n_layers"]):
            k = k.replace(f"transformers.{i}.self_attn.", f"self_attn.{i}.").replace(
                f"transformers.{i}.cross_attn.", f"cross_attn.{i}.")
        renamed[k] = v
    torch.save(renamed, d / "superpoint_lightglue.pth")
    return d / "superpoint_v1.pth", d / "superpoint_lightglue.pth"


# ---------------------------------------------------------------------------- conventions (pure functions)


def test_depth_to_space_puts_channel_8dy_plus_dx_at_its_pixel():
    import torch

    from limloc.superpoint import cell_scores

    logits = torch.full((1, 65, 3, 4), -20.0)
    cells = [((0, 0), (0, 0)), ((1, 2), (5, 3)), ((2, 3), (7, 7)), ((0, 3), (2, 6))]  # (cell i, j), (dy, dx)
    for (i, j), (dy, dx) in cells:
        logits[0, 8 * dy + dx, i, j] = 20.0
    for i in range(3):  # cells without a peak: the dustbin wins
        for j in range(4):
            if (i, j) not in [c for c, _ in cells]:
                logits[0, 64, i, j] = 20.0
    s = cell_scores(logits)[0]
    assert s.shape == (24, 32)
    peaks = {tuple(p) for p in torch.nonzero(s > 0.5).tolist()}
    assert peaks == {(8 * i + dy, 8 * j + dx) for (i, j), (dy, dx) in cells}


def test_nms_keeps_window_maxima_and_restores_shadowed_ones():
    import torch

    from limloc.superpoint import suppress

    s = torch.zeros(1, 20, 40)
    s[0, 10, 5] = 0.9
    s[0, 10, 8] = 0.5   # within 4 px of the 0.9: suppressed
    s[0, 10, 12] = 0.7  # 7 px from the 0.9 but within 4 px of the suppressed 0.5 only: kept
    s[0, 10, 30] = 0.3  # far from all: kept
    out = suppress(s, 4)[0]
    kept = {tuple(p) for p in torch.nonzero(out).tolist()}
    assert kept == {(10, 5), (10, 12), (10, 30)}
    assert torch.equal(suppress(s, 0), s)


def test_descriptor_sampling_grid_is_centred_on_cells():
    """Cell j of the coarse map is centred at pixel 8 j + 3.5; in between, bilinear."""
    import torch

    from limloc.superpoint import sample_descriptors

    h, w = 5, 7
    jj, ii = torch.meshgrid(torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32), indexing="xy")
    coarse = torch.stack([torch.ones(h, w), jj, ii])  # descriptor (1, j, i) before normalisation
    kp = torch.tensor([[3.5, 3.5], [8 * 3 + 3.5, 8 * 2 + 3.5], [8 * 6 + 3.5, 8 * 4 + 3.5], [10.0, 21.0], [0.0, 0.0]])
    out = sample_descriptors(coarse, kp)
    u = ((kp - 3.5) / 8).clamp(min=0)  # the border clamps
    want = torch.nn.functional.normalize(torch.stack([torch.ones(len(kp)), u[:, 0], u[:, 1]], 1), dim=1)
    torch.testing.assert_close(out, want, atol=1e-6, rtol=0)
    assert sample_descriptors(coarse, torch.zeros(0, 2)).shape == (0, 3)


# ---------------------------------------------------------------------------- loading


def test_weight_files_are_checked_with_one_line_errors(weights, tmp_path):
    import torch

    from limloc.features import FeatureConfig, extract_features, require_extractor
    from limloc.learned import glue_match

    sp, lg = weights
    img = demo_gray()
    with pytest.raises(LimlocError, match="--superpoint-weights"):
        extract_features(img, FeatureConfig(name="superpoint"))
    with pytest.raises(LimlocError, match="--superpoint-weights"):
        require_extractor(FeatureConfig(name="superpoint"))
    with pytest.raises(LimlocError, match="not found"):
        require_extractor(FeatureConfig(name="superpoint", superpoint_weights=str(tmp_path / "none.pth")))
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    foreign = tmp_path / "foreign.pth"
    torch.save({"encoder.weight": torch.zeros(3)}, foreign)
    state = torch.load(sp, weights_only=True)
    narrow = dict(state, **{"convDb.weight": torch.zeros(128, 256, 1, 1), "convDb.bias": torch.zeros(128)})
    torch.save(narrow, tmp_path / "narrow.pth")
    for path, msg in ((garbage, "not a PyTorch weight file"), (foreign, "lacks conv1a.bias"),
                      (tmp_path / "narrow.pth", "another shape")):
        with pytest.raises(LimlocError, match=msg) as e:
            extract_features(img, FeatureConfig(name="superpoint", superpoint_weights=str(path)))
        assert "\n" not in str(e.value)
    # Training checkpoints: weights under "state_dict" with a "module." prefix are found.
    torch.save({"state_dict": {f"module.{k}": v for k, v in state.items()}, "epoch": 3}, tmp_path / "ckpt.pth")
    a = extract_features(img, FeatureConfig(name="superpoint", superpoint_weights=str(sp), max_keypoints=300))
    b = extract_features(img, FeatureConfig(name="superpoint", superpoint_weights=str(tmp_path / "ckpt.pth"),
                                            max_keypoints=300))
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    # LightGlue: a SuperPoint file is not a LightGlue checkpoint; no file at all is refused.
    kp, d = a.keypoints[:50], a.descriptors[:50]
    with pytest.raises(LimlocError, match="not a superpoint LightGlue checkpoint"):
        glue_match(kp, d, (640, 480), kp, d, (640, 480), "superpoint", weights=str(sp))
    with pytest.raises(LimlocError, match="--superpoint-lightglue-weights"):
        glue_match(kp, d, (640, 480), kp, d, (640, 480), "superpoint")
    pairs, scores = glue_match(kp, d, (640, 480), kp, d, (640, 480), "superpoint", weights=str(lg))
    assert pairs.shape[1] == 2 and len(pairs) == len(scores) and pairs.dtype == np.int64


def test_matcher_takes_the_lightglue_file_from_the_features(weights):
    from limloc.features import FeatureConfig
    from limloc.matching import MatcherConfig, resolve_matcher

    sp, lg = weights
    feats = FeatureConfig(name="superpoint", superpoint_weights=str(sp), superpoint_lightglue_weights=str(lg))
    m = resolve_matcher(MatcherConfig(), feats)
    assert (m.name, m.features, m.weights) == ("lightglue", "superpoint", str(lg))
    assert resolve_matcher(MatcherConfig(name="nn"), feats).weights is None
    with pytest.raises(LimlocError, match="--superpoint-lightglue-weights"):
        resolve_matcher(MatcherConfig(), FeatureConfig(name="superpoint", superpoint_weights=str(sp)))
    with pytest.raises(LimlocError, match="file path"):
        FeatureConfig(name="superpoint", superpoint_weights="")


# ---------------------------------------------------------------------------- extraction


def test_extraction_shapes_and_pixel_convention(weights):
    """Keypoints are score-map indices in image pixels; content moved by one cell (8 px) moves them by 8 px."""
    from limloc.features import FeatureConfig, extract_features

    sp, _ = weights
    img = demo_gray()
    cfg = FeatureConfig(name="superpoint", superpoint_weights=str(sp), max_keypoints=800)
    f = extract_features(img, cfg)
    n = len(f)
    assert n == 800 and f.image_size == (640, 480)
    assert f.keypoints.dtype == np.float32 and f.descriptors.shape == (n, 256)
    np.testing.assert_array_equal(f.keypoints, np.round(f.keypoints))  # whole pixels, centres at integers
    assert (f.keypoints >= 4).all() and (f.keypoints[:, 0] <= 635).all() and (f.keypoints[:, 1] <= 475).all()
    assert len(np.unique(f.keypoints, axis=0)) == n
    assert np.all(np.diff(f.scores) <= 0)
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    g = extract_features(img, cfg)
    np.testing.assert_array_equal(f.keypoints, g.keypoints)

    # Shift by one cell: interior keypoints and their descriptors move with the content.
    wide = FeatureConfig(name="superpoint", superpoint_weights=str(sp), max_keypoints=100000)
    a = extract_features(img, wide)
    moved = np.zeros_like(img)
    moved[:, 8:] = img[:, :-8]
    b = extract_features(moved, wide)
    inner = (a.keypoints[:, 0] > 40) & (a.keypoints[:, 0] < 590) & (a.keypoints[:, 1] > 40) & (a.keypoints[:, 1] < 440)
    index_b = {tuple(k): i for i, k in enumerate(b.keypoints.tolist())}
    hits = [(i, index_b.get((x + 8, y))) for i, (x, y) in zip(np.flatnonzero(inner), a.keypoints[inner].tolist())]
    found = [(i, j) for i, j in hits if j is not None]
    assert len(found) > 0.95 * len(hits) > 100, (len(found), len(hits))
    ia, ib = np.array(found).T
    np.testing.assert_allclose(a.descriptors[ia], b.descriptors[ib], atol=1e-4)


def test_large_images_are_downscaled_and_mapped_back(weights):
    import cv2

    from limloc.features import FeatureConfig, extract_features

    sp, _ = weights
    img = demo_gray()
    big = cv2.resize(img, (1280, 960), interpolation=cv2.INTER_LINEAR)
    cfg = FeatureConfig(name="superpoint", superpoint_weights=str(sp), max_keypoints=500, resize_max=640)
    f = extract_features(big, cfg)
    assert f.image_size == (1280, 960)
    # Resized-image pixel k maps to (k + 0.5) * 2 - 0.5 = 2 k + 0.5 in the input.
    np.testing.assert_allclose((f.keypoints - 0.5) / 2, np.round((f.keypoints - 0.5) / 2), atol=1e-4)
    assert f.keypoints[:, 0].max() > 1000


# ---------------------------------------------------------------------------- CLI


def test_build_map_and_localize_record_and_use_the_weight_files(weights, tmp_path):
    from limloc.cli import main

    sp, lg = weights
    small = tmp_path / "demo"  # every 7th reference keeps the random-weight build short
    shutil.copytree(DEMO, small)
    ref = small / "reference"
    names = sorted(p.name for p in (ref / "images").iterdir())
    keep = set(names[::7])
    for n in set(names) - keep:
        (ref / "images" / n).unlink()
        (ref / "depth" / f"{n}.png").unlink(missing_ok=True)
    for f in ("intrinsics.json", "extrinsics.json"):
        d = json.loads((ref / f).read_text())
        (ref / f).write_text(json.dumps({k: v for k, v in d.items() if k in keep}))

    out = tmp_path / "map"
    assert main(["build-map", str(small), str(out), "--features", "superpoint", "--max-keypoints", "400",
                 "--quiet", "--superpoint-weights", str(sp)]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["config"]["features"]["name"] == "superpoint"
    assert stats["config"]["features"]["superpoint_weights"] == str(sp.resolve())
    assert stats["totals"]["images"] == len(keep) and stats["totals"]["lift_ratio"] > 0.95
    # LightGlue weights: not recorded at build, so localize needs the flag (one-line error without it).
    assert main(["localize", str(out), str(small), str(tmp_path / "no"), "--max-queries", "1"]) == 2
    assert not (tmp_path / "no").exists()
    loc = tmp_path / "loc"
    assert main(["localize", str(out), str(small), str(loc), "--max-queries", "2", "--top-k", "2",
                 "--superpoint-lightglue-weights", str(lg), "--export-hloc", str(tmp_path / "hloc")]) == 0
    log = json.loads((loc / "log.json").read_text())
    assert log["features"] == "superpoint" and log["matcher"] == "lightglue"
    assert len(log["per_query"]) == 2
    from limloc.mapio import read_features_h5

    q = log["per_query"][0]["name"]
    assert read_features_h5(tmp_path / "hloc" / "features.h5", [q])[q].dim == 256
