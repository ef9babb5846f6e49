"""LiM-Loc with ALIKED + LightGlue on real data (7-Scenes redkitchen, default import).

Skipped without the data or without the learned extra (``make test-learned``). All 113 references
and 50 queries; ALIKED detects about 480 keypoints per 640 x 480 Kinect image at its reference
threshold, so the 4096 cap does not bind. On two shared (heavily loaded) cores the map took 11
minutes and localization about 6 s per query (ten LightGlue pairs); the image-only comparison,
which matches 1,300 reference pairs with LightGlue, is left to ``limloc evaluate``. Measured:
50/50 localized, median 1.28 cm / 0.53 deg, 92 % at (5 cm, 5 deg), 38 % at (1 cm, 1 deg), lift
ratio 98.8 % (SIFT with 4096 keypoints: 0.87 cm, 98 %, 58 %).
"""

from __future__ import annotations

import json

import pytest

from limloc.learned import missing_packages

pytestmark = pytest.mark.realdata

MISSING = missing_packages()


@pytest.fixture(scope="module")
def aliked_eval(realdata_dataset, tmp_path_factory):
    if MISSING:
        pytest.skip(f"learned extra not installed (missing {', '.join(MISSING)}): run `make test-learned`")
    from limloc.evaluate import run_evaluation

    out = tmp_path_factory.mktemp("realdata_aliked")
    res = run_evaluation(realdata_dataset, out, methods=["limloc"], features="aliked")
    print(json.dumps({m: {k: e[k] for k in ("recall", "median_t_m", "median_r_deg", "localized", "lift_ratio",
                                            "keypoints_per_image", "extract_seconds_median",
                                            "query_seconds_median")} for m, e in res["methods"].items()}, indent=1))
    return res


def test_aliked_lightglue_on_real_data(aliked_eval):
    e = aliked_eval["methods"]["limloc"]
    assert e["features"] == "aliked" and e["matcher"] == "lightglue"
    assert e["localized"] >= 48
    assert e["median_t_m"] <= 0.02
    assert e["recall"]["5cm_5deg"] >= 85.0
    assert e["lift_ratio"] >= 0.9
    assert e["keypoints_per_image"] >= 300
