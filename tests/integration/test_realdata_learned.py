"""LiM-Loc with ALIKED + LightGlue on real data (7-Scenes redkitchen, default import).

Skipped without the data or without the learned extra (``make test-learned``). All 113 references
and 50 queries, ALIKED in top-k mode (the default) with 2,048 keypoints per image: LightGlue's CPU
time grows with the square of the count (one float32 pair: 0.3 s at 480, 2 s at 2,048, 6.6 s at
4,096 keypoints on two shared cores); a query matches its three best-retrieved references first
(``match_first``) and the nearest ones of its first pose, 3-4 pairs. The image-only
comparison, which matches 1,300 reference pairs with LightGlue, is left to ``limloc evaluate``.
At the reference threshold 0.2 ALIKED found only about 480 keypoints per image here and localized
worse than SIFT (92 % at (5 cm, 5 deg), median 1.28 cm).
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
    from limloc.evaluate import EvalConfig, run_evaluation
    from limloc.features import FeatureConfig

    out = tmp_path_factory.mktemp("realdata_aliked") / "out"
    config = EvalConfig(features=FeatureConfig(name="aliked", max_keypoints=2048))
    res = run_evaluation(realdata_dataset, out, methods=["limloc"], config=config, features="aliked")
    print(json.dumps({m: {k: e[k] for k in ("recall", "median_t_m", "median_r_deg", "localized", "lift_ratio",
                                            "keypoints_per_image", "extract_seconds_median",
                                            "query_seconds_median")} for m, e in res["methods"].items()}, indent=1))
    return res


def test_aliked_lightglue_on_real_data(aliked_eval):
    e = aliked_eval["methods"]["limloc"]
    assert e["features"] == "aliked" and e["matcher"] == "lightglue"
    assert e["match_first"] == 3 and e["match_precision"] in ("float32", "bfloat16")
    assert e["inlier_ratio"] >= 0.8
    assert e["localized"] >= 48
    assert e["median_t_m"] <= 0.02
    assert e["recall"]["5cm_5deg"] >= 85.0
    assert e["lift_ratio"] >= 0.9
    assert e["keypoints_per_image"] >= 2000  # top-k: the budget, not the threshold, sets the count
