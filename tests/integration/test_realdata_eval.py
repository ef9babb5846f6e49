"""The evaluation on real data (7-Scenes redkitchen, default import): LiM-Loc, No-HPR, both
image-only maps (COLMAP's point triangulator, the default, and limloc's DLT), and Reference Image
Reduction against uniform thinning to the same count.

All 113 references and 50 queries, SIFT, hloc's 12 px PnP threshold: the six map builds take
about five minutes on two cores. Measured (`limloc evaluate ... --methods limloc,image-only-dlt,
image-only-colmap`), recall at (1cm,1°) / (3cm,1°) / (5cm,5°) and median: LiM-Loc 76 / 100 / 100,
0.60 cm; image-only with COLMAP 64 / 100 / 100, 0.79 cm; image-only with DLT 56 / 94 / 98, 0.83 cm.
All sit near this data's ground-truth floor (KinectFusion poses of the depth camera, colour camera
not calibrated to it: about 1 cm and 0.3-1.5 deg).
"""

import json

import pytest

from limloc.evaluate import EvalConfig, run_evaluation

pytestmark = pytest.mark.realdata

FINE = ("1cm_1deg", "3cm_1deg", "5cm_1deg", "5cm_5deg")


@pytest.fixture(scope="module")
def realdata_eval(realdata_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("realdata_eval") / "out"
    res = run_evaluation(realdata_dataset, out,
                         methods=["limloc", "no-hpr", "image-only", "image-only-dlt", "limloc-rir", "thin"],
                         config=EvalConfig())
    print(json.dumps({m: {k: e[k] for k in ("recall", "median_t_m", "median_r_deg", "localized", "lift_ratio",
                                            "query_seconds_median")} for m, e in res["methods"].items()}, indent=1))
    return out, res


def test_limloc_targets_on_real_data(realdata_eval):
    _, res = realdata_eval
    lim, img = res["methods"]["limloc"], res["methods"]["image-only"]
    assert lim["localized"] >= 49
    assert lim["median_t_m"] <= 0.015
    assert lim["recall"]["5cm_5deg"] >= 95.0
    # The LiDAR map lifts nearly every keypoint, and closer to the depth maps than triangulation.
    assert lim["lift_ratio"] >= 0.9 > 0.5 > img["lift_ratio"]
    assert lim["keypoint_error"]["median_m"] < 0.5 * img["keypoint_error"]["median_m"]
    assert lim["retrieval_recall"] >= 95.0


def test_limloc_not_behind_image_only_at_fine_thresholds(realdata_eval):
    _, res = realdata_eval
    lim, img = res["methods"]["limloc"], res["methods"]["image-only"]
    # Within one query (2 points) on average over the fine thresholds; runs vary by about that.
    gaps = [lim["recall"][k] - img["recall"][k] for k in FINE]
    assert sum(gaps) / len(gaps) >= -2.0, gaps
    assert lim["median_t_m"] <= img["median_t_m"] + 0.002


def test_colmap_image_only_map_is_the_stronger(realdata_eval):
    """The default image-only map (COLMAP's triangulator) is the stronger of the two here, which is
    why it is the default: mean recall over the thresholds 95.5 against 92.0 % measured."""
    from limloc.evaluate import image_only_strength

    _, res = realdata_eval
    colmap, dlt = res["methods"]["image-only"], res["methods"]["image-only-dlt"]
    assert colmap["triangulator"] == "colmap" and dlt["triangulator"] == "dlt"
    assert image_only_strength(colmap) > image_only_strength(dlt)
    assert colmap["lift_ratio"] > dlt["lift_ratio"]


def test_limloc_leads_the_stronger_image_only_map(realdata_eval):
    """The lead at the finest threshold that separates the maps, against the stronger image-only map
    (measured: +12 at (1 cm, 1 deg), 76 vs 64 %; +20 against the DLT map, 76 vs 56 %). Eight points
    leaves two queries of run-to-run variation."""
    _, res = realdata_eval
    lim = res["methods"]["limloc"]
    for key, lead in (("image-only", 8.0), ("image-only-dlt", 16.0)):
        img = res["methods"][key]
        gaps = {k: lim["recall"][k] - img["recall"][k] for k in FINE}
        assert max(gaps.values()) >= lead, (key, gaps)


def test_no_hpr_not_above_limloc(realdata_eval):
    """One room with few occluders, where the splatted virtual image already hides most of what HPR
    removes: measured 98 vs 100 % at (3-10 cm, 1 deg) with a fixed refinement neighbourhood; since
    the lift grows sparse neighbourhoods both are 100 % there. At (1 cm, 1 deg), this data's floor
    (the colour camera is not calibrated to the depth camera's ground truth), they differ by a
    query either way: 80 / 80 % with one spacing for the cloud, 80 / 82 % with per-point spacings
    (medians 0.56 / 0.61 cm)."""
    _, res = realdata_eval
    lim, nohpr = res["methods"]["limloc"], res["methods"]["no-hpr"]
    coarse = [k for k in FINE if k != "1cm_1deg"]
    assert sum(nohpr["recall"][k] for k in coarse) <= sum(lim["recall"][k] for k in coarse)
    one_query = 100.0 / res["queries"]
    assert nohpr["recall"]["1cm_1deg"] <= lim["recall"]["1cm_1deg"] + one_query + 1e-9


def test_rir_reduces_the_map_without_losing_localization(realdata_eval):
    """Measured on this import: RIR keeps 74 of 113 images (65.5 %); recall at (5cm,5deg) /
    (10cm,10deg) full 100 / 100, RIR 98 / 100, thinning to 74 images 100 / 100 (the denser import
    of the README: RIR 100 / 100 at 44 %, thinning 98 / 100)."""
    out, res = realdata_eval
    full, rir, thin = (res["methods"][m] for m in ("limloc", "limloc-rir", "thin"))
    report = json.loads((out / "rir.json").read_text())
    assert report["config"]["selection"] == "cover"
    assert rir["reference_images"] == thin["reference_images"] == report["kept_count"] <= 0.8 * full["reference_images"]
    # Every removed image has a kept partner it is redundant with, by the thresholds of the run.
    kept = set(report["kept"])
    cfg = report["config"]
    assert len(report["removed"]) == full["reference_images"] - len(kept)
    for r in report["removed"]:
        assert r["kept_partner"] in kept and r["removed"] not in kept
        assert r["cos"] >= cfg["cos_threshold"] and r["overlap"] >= cfg["min_overlap"] - 1e-4
    # Localization survives the reduction: within a query (2 points) of the full map at 10 cm and
    # two queries at 5 cm, and as close to thinning's (one trajectory: thinning suits it).
    assert rir["localized"] >= 49
    assert rir["recall"]["10cm_10deg"] >= full["recall"]["10cm_10deg"] - 2.0
    assert rir["recall"]["5cm_5deg"] >= full["recall"]["5cm_5deg"] - 4.0
    for k in ("5cm_5deg", "10cm_10deg"):
        assert rir["recall"][k] >= thin["recall"][k] - 4.0, k
    assert rir["lift_ratio"] >= 0.9
