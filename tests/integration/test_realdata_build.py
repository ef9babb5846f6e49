"""The map builder on the real 7-Scenes redkitchen import (every 8th reference image).

The cloud is fused from the reference depth maps themselves, so lifting through it should agree
with each image's own depth to about the fusion blur (1 cm voxels, Kinect noise, pose drift).
Numbers measured on the full import are in the build's stats.json (see the report of the build
command); this test keeps to a subset to stay within a couple of minutes.
"""

from __future__ import annotations

import json

import pytest

from limloc.build import BuildConfig, build_map
from limloc.dataset import load_dataset
from limloc.mapio import load_map

pytestmark = pytest.mark.realdata

EVERY = 8


def test_build_on_real_subset(realdata_dataset, tmp_path):
    ds = load_dataset(realdata_dataset)
    names = [v.name for v in ds.references[::EVERY]]
    out = tmp_path / "map"
    stats = build_map(ds, out, BuildConfig(), progress=False, names=names)
    t = stats["totals"]
    assert t["images"] == len(names) >= 10
    assert t["lift_ratio"] >= 0.9, json.dumps(t)
    e = stats["lift_error_m"]
    assert e["median"] <= 0.03, json.dumps(e)
    assert stats["visibility"]["precision"] is not None
    m = load_map(out)
    assert m.names == sorted(names)
    assert m.num_points3D == t["points3D"]
