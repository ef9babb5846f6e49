"""Map QA without ground truth: do the reference images agree with each other through the cloud?

A LiM-Loc map inherits every error of the registration between the cloud and the reference poses.
Two references that see the same surface point through a match should lift it to the same 3D
point, and each lifted point should reproject onto the other image's keypoint. For each reference
and its pose neighbours (:func:`limloc.baseline.pairs_from_poses`) the keypoints are matched with
the map's own matcher and the matches verified without the poses (an essential matrix by RANSAC on
normalised coordinates, so a wrong pose does not remove the matches that reveal it). For every
verified match whose two keypoints were both lifted:

- ``residual_px``: the pixel distance from each lifted point's projection into the other image to
  that image's keypoint (two residuals per match);
- ``disagreement_m``: the distance between the two lifted points.

Per pair: medians and 90th percentiles. Per image, over its pairs: ``consistency_px`` is the lower
median of its pairs' median residuals (a good image with half its neighbours off still scores by
its good pairs, while an image whose own pose is off disagrees with all of them) and
``consistency_m`` the same of the 3D medians; the p90 of all its residuals beside them. ``worst``
orders the images by ``consistency_px``, then ``consistency_m`` (:data:`SCORE`).

Beside the scores, each image carries the build's own counts from the map's stats.json: its
keypoint fates and ``depth_edge_risk``, the share of its lifted keypoints whose point's depth
disagrees with virtual-image pixels around them (:func:`limloc.lift.depth_edge_risk`), the
keypoints a small pose error would move onto another surface.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .atomic import check_output
from .errors import LimlocError
from .matching import MatcherConfig, match_features, resolve_matcher

# Residual arrows of every scored image, as drawn under worst/, in the rerun log and in the viewer.
RESIDUALS = "residuals.npz"
# Residual colours saturate here (pixels): plots, arrows and the viewer's frustum colours.
RESIDUAL_FULL_PX = 10.0

SCORE = ("consistency_px: the lower median over an image's verified neighbour pairs of the pair's median "
         "reprojection residual (pixels) of lifted points matched between the two images; ties by consistency_m")


@dataclass(frozen=True)
class QAConfig:
    """Consistency check parameters.

    neighbors: pose neighbours matched with each reference (nearest centres facing within max_angle_deg).
    max_angle_deg: viewing directions of a pair differ by at most this.
    verify_px: essential-matrix RANSAC threshold (pixels, at the mean focal length).
    min_matches: a pair counts only with at least this many verified matches whose keypoints are both lifted.
    worst: worst images drawn under OUT/worst/.
    matcher: ``auto``: the map features' own matcher.
    """

    neighbors: int = 6
    max_angle_deg: float = 45.0
    verify_px: float = 2.0
    min_matches: int = 20
    worst: int = 5
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    seed: int = 0

    def __post_init__(self):
        if self.neighbors < 1:
            raise LimlocError(f"qa neighbors must be >= 1, got {self.neighbors}")
        if not self.verify_px > 0 or not self.max_angle_deg > 0:
            raise LimlocError("qa verify_px and max_angle_deg must be positive")
        if self.min_matches < 1 or self.worst < 0:
            raise LimlocError("qa min_matches must be >= 1 and worst >= 0")


@dataclass(frozen=True)
class PairResidual:
    """One verified pair (image names a, b): matched keypoint indices and their residuals.

    kp_a, kp_b: (K,) keypoint indices of matches whose keypoints are both lifted.
    residual_a: (K,) px, b's lifted point projected into a against a's keypoint (inf behind a).
    residual_b: (K,) px, a's lifted point projected into b against b's keypoint.
    disagreement_m: (K,) distance between the two lifted points.
    verified: verified matches of the pair (lifted or not).
    """

    a: str
    b: str
    kp_a: np.ndarray
    kp_b: np.ndarray
    residual_a: np.ndarray
    residual_b: np.ndarray
    disagreement_m: np.ndarray
    verified: int

    @property
    def residuals(self) -> np.ndarray:
        return np.concatenate([self.residual_a, self.residual_b])


def verify_without_poses(kp0: np.ndarray, kp1: np.ndarray, cam0, cam1, threshold_px: float,
                         seed: int = 0) -> np.ndarray:
    """(K,) bool: matches (kp0[k], kp1[k]) consistent with some essential matrix (RANSAC), no pose used."""
    import cv2

    if len(kp0) < 8:
        return np.zeros(len(kp0), bool)
    x0 = cam0.unproject(kp0)[:, :2]
    x1 = cam1.unproject(kp1)[:, :2]
    f = 0.5 * (np.mean(cam0.focal_lengths) + np.mean(cam1.focal_lengths))
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=threshold_px / f)
    if E is None or mask is None:
        return np.zeros(len(kp0), bool)
    return mask.reshape(-1).astype(bool)


def reprojection_residuals(points_world: np.ndarray, keypoints: np.ndarray, camera, pose) -> np.ndarray:
    """(K,) pixel distance between each point's projection and its keypoint (inf behind the camera)."""
    uv, ok = camera.project(pose.transform(points_world))
    err = np.full(len(keypoints), np.inf)
    err[ok] = np.linalg.norm(uv[ok] - keypoints[ok].astype(np.float64), axis=1)
    return err


def pair_residuals(lmap, a: str, b: str, config: QAConfig, matcher: MatcherConfig) -> PairResidual:
    """Match a and b, verify without poses, and measure the lifted points' agreement."""
    fa, fb = lmap.features[a], lmap.features[b]
    m = match_features(fa, fb, matcher).pairs
    ok = verify_without_poses(fa.keypoints[m[:, 0]], fb.keypoints[m[:, 1]], lmap.cameras[a], lmap.cameras[b],
                              config.verify_px, config.seed)
    m = m[ok]
    ra, rb = lmap.point_rows[a][m[:, 0]], lmap.point_rows[b][m[:, 1]]
    both = (ra >= 0) & (rb >= 0)
    m, ra, rb = m[both], ra[both], rb[both]
    xa, xb = lmap.xyz[ra], lmap.xyz[rb]
    return PairResidual(
        a, b, m[:, 0], m[:, 1],
        reprojection_residuals(xb, fa.keypoints[m[:, 0]], lmap.cameras[a], lmap.poses[a]),
        reprojection_residuals(xa, fb.keypoints[m[:, 1]], lmap.cameras[b], lmap.poses[b]),
        np.linalg.norm(xa - xb, axis=1), int(ok.sum()))


def _stat(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else None


def lower_median(values: list[float]) -> float | None:
    """The lower of the two middle values (the middle one for an odd count); None when empty."""
    v = sorted(values)
    return float(v[(len(v) - 1) // 2]) if v else None


def pair_summary(p: PairResidual) -> dict:
    r = p.residuals
    return {"images": [p.a, p.b], "verified": p.verified, "matches": int(len(p.kp_a)),
            "median_px": _stat(r, 50), "p90_px": _stat(r, 90),
            "median_m": _stat(p.disagreement_m, 50), "p90_m": _stat(p.disagreement_m, 90)}


def image_scores(names: list[str], pairs: list[PairResidual], config: QAConfig) -> dict[str, dict]:
    """Per image: consistency_px / _m (lower median over its counted pairs), p90s, pair and match counts."""
    out = {}
    for n in names:
        mine = [p for p in pairs if n in (p.a, p.b) and len(p.kp_a) >= config.min_matches]
        res = [p.residual_a if p.a == n else p.residual_b for p in mine]
        res_all = np.concatenate([p.residuals for p in mine]) if mine else np.zeros(0)
        dis_all = np.concatenate([p.disagreement_m for p in mine]) if mine else np.zeros(0)
        out[n] = {
            "consistency_px": lower_median([m for m in (_stat(p.residuals, 50) for p in mine) if m is not None]),
            "consistency_px_p90": _stat(res_all, 90),
            "consistency_m": lower_median([_stat(p.disagreement_m, 50) for p in mine]),
            "consistency_m_p90": _stat(dis_all, 90),
            "own_residual_px": _stat(np.concatenate(res) if res else np.zeros(0), 50),
            "pairs": len(mine),
            "matches": int(sum(len(p.kp_a) for p in mine)),
        }
    return out


def worst_order(images: dict[str, dict]) -> list[str]:
    """Names, worst first by (consistency_px, consistency_m); images without a counted pair last."""
    def key(n):
        e = images[n]
        if e["consistency_px"] is None:
            return (1, 0.0, 0.0, n)
        return (0, -e["consistency_px"], -(e["consistency_m"] or 0.0), n)

    return sorted(images, key=key)


def ground_truth_metrics(lmap, views) -> dict[str, dict]:
    """Per image with a depth map: median / p90 distance of its lifted points to the depth back-projection."""
    from .stages import lift_errors

    out = {}
    for v in views:
        if v.depth_path is None or v.name not in lmap.point_rows:
            continue
        rows = lmap.point_rows[v.name]
        hit = rows >= 0
        e = lift_errors(lmap.features[v.name].keypoints[hit], v.pose.transform(lmap.xyz[rows[hit]]), v.camera,
                        v.load_depth())
        out[v.name] = {"lift_error_median_m": _stat(e, 50), "lift_error_p90_m": _stat(e, 90), "count": int(len(e))}
    return out


def run_qa(map_dir: str | os.PathLike, dataset_path: str | os.PathLike, out: str | os.PathLike,
           config: QAConfig = QAConfig(), overwrite: bool = False, progress: bool = False, rerun=None) -> dict:
    """Score every reference image of a map; write OUT/qa.json, qa.md, consistency.png and worst/*.png.

    rerun: an open limloc.rerun_log.RerunLogger: every reference with its residual arrows and
        scores on the ``image`` timeline (map order).
    Returns the qa.json dict. OUT is written into a temporary sibling and renamed when complete.
    """
    from .baseline import pairs_from_poses
    from .build import read_map_stats
    from .dataset import load_dataset
    from .evaluate import load_localization_map

    t0 = time.perf_counter()
    out = check_output(out, overwrite)
    ds = load_dataset(dataset_path)
    lmap = load_localization_map(map_dir, ds)
    built = read_map_stats(map_dir)[0]["images"]
    names = list(lmap.names)
    if len(names) < 2:
        raise LimlocError(f"{map_dir}: QA needs at least two reference images, got {len(names)}")
    matcher = resolve_matcher(config.matcher, lmap.feature_config or lmap.feature_name)
    idx = pairs_from_poses([lmap.poses[n] for n in names], config.neighbors, config.max_angle_deg)
    it = idx.tolist()
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"qa pairs ({matcher.name})", unit="pair")
    pairs = [pair_residuals(lmap, names[i], names[j], config, matcher) for i, j in it]
    t1 = time.perf_counter()
    images = image_scores(names, pairs, config)
    refs = {v.name: v for v in ds.references}
    gt = ground_truth_metrics(lmap, [refs[n] for n in names])
    for n in names:
        kp = len(lmap.features[n])
        lifted = lmap.num_lifted(n)
        images[n].update({"keypoints": kp, "lifted": lifted, "lift_ratio": lifted / kp if kp else 0.0})
        # The build's own counts (stats.json), not a second derivation of the stages.
        b = built.get(n, {})
        images[n]["fates"] = b.get("fates")
        risk = b.get("depth_edge_risk")
        images[n]["depth_edge_risk"] = None if risk is None else risk["ratio"]
        if n in gt:
            images[n]["ground_truth"] = gt[n]
    worst = worst_order(images)
    counted = [p for p in pairs if len(p.kp_a) >= config.min_matches]
    arrows = {n: residual_arrows(n, lmap, [p for p in counted if n in (p.a, p.b)]) for n in names}
    if rerun is not None:
        from dataclasses import replace

        for i, n in enumerate(names):
            view = replace(refs[n], pose=lmap.poses[n])
            rerun.log_qa_image(i, view, images[n], arrows[n])
    report = {
        "map": str(map_dir), "dataset": str(ds.root), "score": SCORE, "worst": worst,
        "images": images,
        "pairs": [pair_summary(p) for p in pairs],
        "summary": summary(images),
        "config": json.loads(json.dumps(asdict(config))),
        "seconds": {"matching": round(t1 - t0, 3)},
    }
    from .atomic import atomic_directory

    with atomic_directory(out, overwrite) as tmp:
        plot_consistency(images, worst, tmp / "consistency.png")
        write_residuals(tmp / RESIDUALS, arrows)
        for n in worst[: config.worst]:
            if images[n]["pairs"]:
                draw_residuals(refs[n], arrows[n], tmp / "worst" / f"{n}.png")
        report["seconds"]["total"] = round(time.perf_counter() - t0, 3)
        (tmp / "qa.json").write_text(json.dumps(report, indent=1))
        (tmp / "qa.md").write_text(format_markdown(report))
    return report


def summary(images: dict[str, dict]) -> dict:
    """Distribution of consistency_px over the scored images."""
    v = np.array([e["consistency_px"] for e in images.values() if e["consistency_px"] is not None])
    if not len(v):
        return {"scored": 0}
    return {"scored": int(len(v)), "unscored": len(images) - int(len(v)),
            **{f"consistency_px_p{q}": float(np.percentile(v, q)) for q in (10, 50, 90)},
            "consistency_px_max": float(v.max())}


def _fmt(x, nd=2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def format_markdown(report: dict) -> str:
    s = report["summary"]
    lines = [f"# Map QA: {report['map']}", "", f"Dataset {report['dataset']}. Score: {report['score']}.", ""]
    if s.get("scored"):
        lines += [f"{s['scored']} images scored ({s['unscored']} without a counted pair); consistency_px "
                  f"p10 / median / p90 / max: {s['consistency_px_p10']:.2f} / {s['consistency_px_p50']:.2f} / "
                  f"{s['consistency_px_p90']:.2f} / {s['consistency_px_max']:.2f} px.", ""]
    has_gt = any("ground_truth" in e for e in report["images"].values())
    head = "| image | consistency (px) | p90 (px) | consistency (cm) | pairs | matches | lift ratio | depth-edge risk |"
    lines += ["## Images, worst first", "", head + (" lift error vs depth (cm) |" if has_gt else ""),
              "|---" * (8 + has_gt) + "|"]
    for n in report["worst"]:
        e = report["images"][n]
        cm = None if e["consistency_m"] is None else 100 * e["consistency_m"]
        row = (f"| {n} | {_fmt(e['consistency_px'])} | {_fmt(e['consistency_px_p90'])} | {_fmt(cm)} | {e['pairs']} | "
               f"{e['matches']} | {100 * e['lift_ratio']:.1f} % | {_pct(e.get('depth_edge_risk'))} |")
        if has_gt:
            g = e.get("ground_truth", {}).get("lift_error_median_m")
            row += f" {_fmt(None if g is None else 100 * g)} |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_consistency(images: dict[str, dict], worst: list[str], path: Path) -> None:
    plt = _plt()
    names = [n for n in worst if images[n]["consistency_px"] is not None][::-1]
    vals = [images[n]["consistency_px"] for n in names]
    fig, ax = plt.subplots(figsize=(8, max(3.0, 0.12 * len(names) + 1)))
    ax.barh(range(len(names)), vals, color=["#c0392b" if n in worst[:5] else "#7f8c8d" for n in names])
    if len(names) <= 60:
        ax.set_yticks(range(len(names)), names, fontsize=6)
    else:
        ax.set_yticks([])
    ax.set_xlabel("consistency_px: median reprojection residual against pose neighbours (px)")
    ax.set_title("Reference images, worst at the top (red: the five worst)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def residual_arrows(name: str, lmap, pairs: list[PairResidual]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For image ``name``: (K, 2) its matched keypoints, (K, 2) the vectors to where its neighbours'
    lifted points project in it, (K,) their lengths (px); over the given pairs."""
    kps = lmap.features[name].keypoints
    start, vec = [np.zeros((0, 2))], [np.zeros((0, 2))]
    for p in pairs:
        mine, other_kp = (p.kp_a, p.kp_b) if p.a == name else (p.kp_b, p.kp_a)
        other = p.b if p.a == name else p.a
        xyz = lmap.xyz[lmap.point_rows[other][other_kp]]
        uv, ok = lmap.cameras[name].project(lmap.poses[name].transform(xyz))
        k = kps[mine][ok].astype(np.float64)
        start.append(k)
        vec.append(uv[ok] - k)
    start, vec = np.concatenate(start), np.concatenate(vec)
    return start, vec, np.linalg.norm(vec, axis=1)


def arrow_pick(n: int, max_arrows: int) -> np.ndarray:
    """Indices of at most ``max_arrows`` of ``n`` arrows, evenly picked (the drawings show these)."""
    return np.linspace(0, n - 1, min(n, max_arrows)).astype(int) if n else np.zeros(0, int)


def arrow_scale(residual_px: np.ndarray, median_arrow_px: float = 25.0) -> float:
    """How much to lengthen residual arrows so the median one is about ``median_arrow_px`` (1x to 50x)."""
    fin = np.isfinite(residual_px)
    return float(np.clip(median_arrow_px / max(np.median(residual_px[fin]), 1e-9), 1.0, 50.0)) if fin.any() else 1.0


def write_residuals(path: Path, arrows: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """Every image's residual arrows (:func:`residual_arrows`) in one ``.npz``: ``names`` (M,),
    ``offsets`` (M + 1,) into ``keypoints`` / ``vectors`` (K, 2) float32 pixels (centres at integers)."""
    from .atomic import write_npz_atomic

    names = list(arrows)
    counts = [len(arrows[n][0]) for n in names]
    write_npz_atomic(path, names=np.array(names, dtype=str), offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                     keypoints=np.concatenate([arrows[n][0] for n in names] or [np.zeros((0, 2))]).astype(np.float32),
                     vectors=np.concatenate([arrows[n][1] for n in names] or [np.zeros((0, 2))]).astype(np.float32))


def read_residuals(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{name: ((K, 2) keypoints, (K, 2) vectors, (K,) lengths)} from :func:`write_residuals`'s file;
    LimlocError naming the file when it is missing, unreadable or inconsistent."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: residual arrows not found (written by limloc qa)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("names", "offsets", "keypoints", "vectors") if k not in z.files]
            if missing:
                raise LimlocError(f"{path}: not limloc qa residual arrows (no {missing[0]!r} array)")
            names, off, kp, vec = z["names"], z["offsets"], z["keypoints"], z["vectors"]
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise LimlocError(f"{path}: unreadable residual arrows ({e})") from e
    if (names.ndim != 1 or names.dtype.kind != "U" or off.shape != (len(names) + 1,) or off.dtype.kind != "i"
            or kp.ndim != 2 or kp.shape[1:] != (2,) or vec.shape != kp.shape or off[0] != 0 or off[-1] != len(kp)
            or (np.diff(off) < 0).any()):
        raise LimlocError(f"{path}: inconsistent residual arrows (names, offsets and arrays do not agree)")
    if not (np.isfinite(kp).all() and np.isfinite(vec).all()):
        raise LimlocError(f"{path}: residual arrows hold NaN or infinite values")
    out = {}
    for i, n in enumerate(names.tolist()):
        k, v = kp[off[i]:off[i + 1]].astype(np.float64), vec[off[i]:off[i + 1]].astype(np.float64)
        out[n] = (k, v, np.linalg.norm(v, axis=1))
    return out


def read_qa(qa_dir: str | os.PathLike, names=None) -> tuple[dict, dict]:
    """A ``limloc qa`` output: (its qa.json report, its residual arrows), checked.

    names: the map's reference names, when the QA must belong to that map: every one scored, no other.
    Raises LimlocError naming the file and what is wrong.
    """
    from .dataset import read_json

    qa_dir = Path(qa_dir)
    path = qa_dir / "qa.json"
    if not qa_dir.is_dir():
        raise LimlocError(f"{qa_dir}: QA directory not found (written by limloc qa)")
    report = read_json(path, "a limloc qa report")
    images, worst = report.get("images"), report.get("worst")
    if not isinstance(images, dict) or not isinstance(worst, list) or sorted(worst) != sorted(images):
        raise LimlocError(f"{path}: not a limloc qa report (no per-image scores, or 'worst' does not list them)")
    for n, e in images.items():
        v = e.get("consistency_px") if isinstance(e, dict) else "missing"
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0):
            raise LimlocError(f"{path}: image {n!r} has no valid consistency_px ({v!r})")
    if names is not None:
        extra = sorted(set(images) - set(names))
        missing = sorted(set(names) - set(images))
        if extra or missing:
            what = f"scores {extra[0]!r}, not in the map" if extra else f"does not score the map's {missing[0]!r}"
            raise LimlocError(f"{path}: {what}: the QA and the map do not belong together")
    arrows = read_residuals(qa_dir / RESIDUALS)
    unknown = sorted(set(arrows) - set(images))
    if unknown:
        raise LimlocError(f"{qa_dir / RESIDUALS}: arrows for {unknown[0]!r}, which {path} does not score")
    return report, arrows


def draw_residuals(view, arrows: tuple[np.ndarray, np.ndarray, np.ndarray], path: Path, max_arrows: int = 400,
                   median_arrow_px: float = 25.0) -> None:
    """The photo with arrows from keypoints to where the neighbours' matched lifted points project
    (:func:`residual_arrows`), at most ``max_arrows`` (:func:`arrow_pick`), lengthened by
    :func:`arrow_scale`, coloured by residual (yellow 0, red RESIDUAL_FULL_PX and more)."""
    plt = _plt()
    img = view.load_image()
    fig, ax = plt.subplots(figsize=(8, 8 * img.shape[0] / img.shape[1]))
    ax.imshow(img)
    k, d, r = arrows
    pick = arrow_pick(len(k), max_arrows)
    k, d, r = k[pick], d[pick], r[pick]
    fin = np.isfinite(r)
    scale = arrow_scale(r, median_arrow_px)
    if len(k):
        ax.quiver(k[:, 0], k[:, 1], scale * d[:, 0], scale * d[:, 1], r, angles="xy", scale_units="xy", scale=1,
                  cmap="autumn_r", width=0.002, clim=(0, RESIDUAL_FULL_PX))
    ax.set_title(f"{view.name}: residuals against its neighbours' points (arrows x{scale:.0f}, "
                 f"median {np.median(r[fin]) if fin.any() else float('nan'):.2f} px)", fontsize=9)
    ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
