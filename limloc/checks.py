"""The catalogue of input checks: which bad input each command refuses, and with what message.

Every check is made by one reader (:mod:`limloc.dataset`, :mod:`limloc.images`,
:mod:`limloc.cloud`, :mod:`limloc.mapio`); this table only says where each applies, so that
docs/input-checks.md (:func:`markdown_table`) and the test that feeds every (check, command) pair
its bad input (tests/test_bad_input.py) are one list. A command refuses with exit 2, one line
``error: <file>: <what is wrong>`` containing ``message``, and writes nothing.

A command is listed for a check when it reads that input: every command that loads a dataset reads
its JSON files, image headers and the presence of its cloud; only the commands that decode an image
(or a depth map, or the cloud's points) meet the faults found by decoding.
"""

from __future__ import annotations

from dataclasses import dataclass

# The commands that read a dataset, in the table's column order.
DATASET_COMMANDS = ("info", "validate", "build-map", "reduce", "triangulate", "localize", "evaluate", "qa",
                    "refine-poses", "view")
# Those that decode the reference images / the query images / the cloud's points / reference depth.
DECODE_REFERENCES = ("validate", "build-map", "reduce", "triangulate", "evaluate", "refine-poses")
DECODE_QUERIES = ("validate", "localize", "evaluate")
READ_CLOUD = ("info", "validate", "build-map", "evaluate", "refine-poses", "view")
# The commands that read a tile store's points (info reads its index only: O(1) on a city's store).
READ_TILE_POINTS = tuple(c for c in READ_CLOUD if c != "info")
READ_DEPTH = ("validate", "build-map", "evaluate")
# The commands that open a map directory.
MAP_COMMANDS = ("localize", "qa", "view")
# The commands that read a limloc qa output (``view --qa``).
QA_COMMANDS = ("view",)
# The commands that read a capture (a kapture directory, an E57 file).
CAPTURE_COMMANDS = ("import kapture", "import e57")


@dataclass(frozen=True)
class Check:
    """One kind of bad input: ``id`` (a test case name), the ``input`` it concerns, the ``fault``,
    a fragment of the one-line ``message``, and the ``commands`` that refuse it."""

    id: str
    input: str
    fault: str
    message: str
    commands: tuple[str, ...]


def _c(id, input, fault, message, commands=DATASET_COMMANDS) -> Check:
    return Check(id, input, fault, message, tuple(commands))


REF = "reference image"
CHECKS: tuple[Check, ...] = (
    # dataset JSON files
    _c("intrinsics-missing", "intrinsics.json", "missing", "intrinsics.json: file not found"),
    _c("intrinsics-directory", "intrinsics.json", "a directory", "intrinsics.json: file not found"),
    _c("intrinsics-unreadable", "intrinsics.json", "read fails (I/O error)", "intrinsics.json: unreadable file"),
    _c("intrinsics-binary", "intrinsics.json", "binary garbage", "malformed JSON"),
    _c("intrinsics-truncated", "intrinsics.json", "truncated", "intrinsics.json: malformed JSON"),
    _c("extrinsics-malformed", "extrinsics.json", "malformed", "extrinsics.json: malformed JSON"),
    _c("query-intrinsics-truncated", "query/intrinsics.json", "truncated", "query/intrinsics.json: malformed JSON"),
    _c("image-name-too-long", "intrinsics.json", "an image name that is no relative path",
       "must be a relative path inside images/"),
    # cameras and poses
    _c("camera-model-unknown", "intrinsics.json", "unknown camera model", "unknown camera model 'FISHEYE_9000'"),
    _c("camera-params-not-numbers", "intrinsics.json", "params not numbers", "params: expected a list of numbers"),
    _c("camera-params-huge", "intrinsics.json", "a 400-digit parameter", "intrinsics.json"),
    _c("pose-not-orthonormal", "extrinsics.json", "rotation not orthonormal", "rotation is not orthonormal"),
    _c("pose-nan", "extrinsics.json", "NaN", "NaN or infinite"),
    _c("pose-infinite", "extrinsics.json", "infinite", "NaN or infinite"),
    _c("pose-strings", "extrinsics.json", "strings for numbers", "expected a 4x4 list of numbers"),
    _c("pose-huge", "extrinsics.json", "a 400-digit translation", "world_from_cam"),
    _c("query-pose-not-orthonormal", "query/extrinsics.json", "rotation not orthonormal",
       "query/extrinsics.json['query_000.jpg'].world_from_cam: rotation is not orthonormal"),
    # photos: what the header says (every command), what decoding finds (the commands that decode)
    _c("image-missing", REF, "listed but absent", "image listed in intrinsics.json is missing"),
    _c("image-wrong-size", REF, "size differs from the intrinsics", "image is 80x60 but intrinsics.json says 160x120"),
    _c("image-not-an-image", REF, "not an image", "unreadable image"),
    _c("image-200-mpx", REF, "header claims 200 Mpx", "unreadable image (DecompressionBombError)"),
    _c("image-16-bit", REF, "16-bit PNG", "unsupported image mode"),
    _c("image-cmyk", REF, "CMYK JPEG", "unsupported image mode CMYK"),
    _c("image-exif-rotated", REF, "EXIF orientation other than upright", "EXIF orientation 6"),
    _c("image-truncated", REF, "truncated data", "image data is corrupt or truncated", DECODE_REFERENCES),
    _c("query-image-truncated", "query image", "truncated data", "image data is corrupt or truncated", DECODE_QUERIES),
    # reference depth maps (ground truth)
    _c("depth-truncated", "reference depth map", "truncated data", "depth data is corrupt or truncated", READ_DEPTH),
    _c("depth-8-bit", "reference depth map", "8-bit, not uint16 millimetres",
       "depth map must be single-channel uint16 millimetres", READ_DEPTH),
    _c("depth-wrong-size", "reference depth map", "size differs from the image", "depth map is 16x12 but the image is 160x120",
       READ_DEPTH),
    # the cloud
    _c("cloud-missing", "pointcloud.ply", "missing", "no pointcloud.ply"),
    _c("cloud-garbage", "pointcloud.ply", "not a PLY file", "pointcloud.ply", READ_CLOUD),
    _c("cloud-truncated", "pointcloud.ply", "truncated", "truncated PLY file", READ_CLOUD),
    _c("cloud-nan", "pointcloud.ply", "NaN points", "NaN or infinite", READ_CLOUD),
    _c("cloud-infinite", "pointcloud.ply", "infinite points", "NaN or infinite", READ_CLOUD),
    _c("cloud-empty", "pointcloud.ply", "no points", "pointcloud.ply", READ_CLOUD),
    _c("cloud-single-point", "pointcloud.ply", "one point", "need at least 4", READ_CLOUD),
    # a tile store in place of the cloud file (limloc.tiles)
    _c("tiles-index-malformed", "pointcloud.tiles/index.json", "malformed", "index.json: malformed JSON", READ_CLOUD),
    _c("tiles-index-points", "pointcloud.tiles/index.json", "a point total the tiles do not hold",
       "but the tiles hold", READ_CLOUD),
    _c("tiles-tile-missing", "pointcloud.tiles", "a listed tile file missing", "tile file missing", READ_CLOUD),
    _c("tiles-tile-truncated", "pointcloud.tiles", "a tile file truncated", "truncated", READ_CLOUD),
    _c("tiles-outside", "pointcloud.tiles", "points moved out of their tile", "not the bounds", READ_TILE_POINTS),
    _c("tiles-nan", "pointcloud.tiles", "a NaN point in a tile", "NaN or infinite", READ_TILE_POINTS),
    _c("tiles-index-spacing", "pointcloud.tiles/index.json", "a spacing that is no positive number",
       "spacing must be null or a finite number > 0", READ_CLOUD),
    _c("tiles-index-count", "pointcloud.tiles/index.json", "a tile count that is no integer",
       "count, start integers", READ_CLOUD),
    _c("tiles-few-points", "pointcloud.tiles", "three points", "need at least 4", READ_TILE_POINTS),
    _c("cloud-and-tiles", "pointcloud.ply", "beside a pointcloud.tiles store", "several clouds"),
)


def _m(id, input, fault, message) -> Check:
    return Check(id, input, fault, message, MAP_COMMANDS)


# A map directory (limloc.mapio.load_map, and the dataset it must belong to).
MAP_CHECKS: tuple[Check, ...] = (
    _m("map-missing", "map directory", "missing", "map directory not found"),
    _m("map-features-missing", "features.h5", "missing", "features.h5: features file not found"),
    _m("map-features-garbage", "features.h5", "not HDF5 data", "features.h5"),
    _m("map-features-truncated", "features.h5", "truncated", "features.h5"),
    _m("map-features-image-missing", "features.h5", "an image of the model has no group", "no features for this image"),
    _m("map-features-count", "features.h5", "keypoint count differs from the model", "points2D in sfm/ but"),
    _m("map-features-nan", "features.h5", "a NaN keypoint", "features.h5"),
    _m("map-sfm-missing", "sfm/", "missing", "COLMAP model directory not found"),
    _m("map-sfm-empty", "sfm/", "empty", "no COLMAP model"),
    _m("map-images-truncated", "sfm/images.bin", "truncated", "images.bin: truncated COLMAP binary file"),
    _m("map-points-truncated", "sfm/points3D.bin", "truncated", "points3D.bin"),
    _m("map-cameras-garbage", "sfm/cameras.bin", "garbage", "cameras.bin"),
    _m("map-images-padded", "sfm/images.bin", "trailing bytes", "unexpected trailing bytes"),
    _m("map-stats-malformed", "stats.json", "malformed", "stats.json: malformed JSON"),
    _m("map-stats-extractor", "stats.json", "unknown feature extractor", "unknown feature extractor 'nope'"),
    _m("map-stats-features-type", "stats.json", "features config not an object", "must be an object"),
    _m("map-stats-newer", "stats.json", "written by a newer limloc (format_version)", "is newer than this limloc reads"),
    _m("map-stats-version-type", "stats.json", "format_version not an integer", "format_version must be a positive integer"),
    _m("map-stats-max-keypoints", "stats.json", "max_keypoints null", "max_keypoints"),
    _m("map-other-dataset", "map + dataset", "the map's images are not the dataset's references",
       "the map and the dataset do not belong together"),
)


def _q(id, input, fault, message) -> Check:
    return Check(id, input, fault, message, QA_COMMANDS)


# A limloc qa output (limloc.qa.read_qa: qa.json and residuals.npz, and the map it must belong to).
QA_CHECKS: tuple[Check, ...] = (
    _q("qa-missing", "QA directory", "missing", "QA directory not found"),
    _q("qa-json-missing", "qa.json", "missing", "qa.json: file not found"),
    _q("qa-json-malformed", "qa.json", "malformed", "qa.json: malformed JSON"),
    _q("qa-json-not-a-report", "qa.json", "no per-image scores", "not a limloc qa report"),
    _q("qa-json-score", "qa.json", "a consistency_px that is not a number", "has no valid consistency_px"),
    _q("qa-other-map", "qa.json + map", "an image of the map not scored", "the QA and the map do not belong together"),
    _q("qa-residuals-missing", "residuals.npz", "missing", "residual arrows not found"),
    _q("qa-residuals-truncated", "residuals.npz", "truncated", "unreadable residual arrows"),
    _q("qa-residuals-offsets", "residuals.npz", "offsets that do not fit the arrays", "inconsistent residual arrows"),
    _q("qa-residuals-nan", "residuals.npz", "a NaN arrow", "NaN or infinite"),
    _q("qa-residuals-unscored", "residuals.npz", "arrows of an image qa.json does not score", "does not score"),
)



def _k(id, input, fault, message) -> Check:
    return Check(id, input, fault, message, ("import kapture",))


def _e(id, input, fault, message) -> Check:
    return Check(id, input, fault, message, ("import e57",))


# Captures: a kapture directory (limloc.importers.kapture.read_kapture and the import's placing
# of records; the message names the file and line of the offending record) and an E57 file
# (limloc.importers.e57; the message names the file and the scan or image).
CAPTURE_CHECKS: tuple[Check, ...] = (
    _k("kapture-missing", "kapture directory", "missing", "kapture directory not found"),
    _k("kapture-no-sensors", "sensors.txt", "missing", "a kapture directory has sensors/sensors.txt"),
    _k("kapture-record-sensor", "records_camera.txt", "a record of a sensor sensors.txt does not define",
       "is not defined in"),
    _k("kapture-record-kind", "records_lidar.txt", "a LiDAR record of a camera", "is a camera, not a lidar"),
    _k("kapture-record-file", "records_camera.txt", "a record whose image file is missing", "record file"),
    _k("kapture-record-timestamp", "records_camera.txt", "a timestamp that is not an integer", "is not an integer"),
    _k("kapture-rig-sensor", "rigs.txt", "a rig of a sensor sensors.txt does not define", "names sensor"),
    _k("kapture-trajectory-device", "trajectories.txt", "a pose of an unknown device", "is neither a sensor"),
    _k("kapture-trajectory-pose", "trajectories.txt", "a pose that is not numbers", "the pose must be numbers"),
    _k("kapture-uncovered", "trajectories.txt + records_camera.txt", "a record after the trajectory's end",
       "is not covered by"),
    _k("kapture-gap", "trajectories.txt + records_camera.txt", "a record in a gap over --max-gap",
       "no gap over"),
    _k("kapture-no-pose", "trajectories.txt + records_camera.txt", "a camera with no trajectory of its own or its rig",
       "has no pose of sensor"),
    _k("kapture-camera-model", "sensors.txt", "a camera model limloc does not support (UNKNOWN_CAMERA)",
       "which limloc does not support"),
    _k("kapture-camera-params", "sensors.txt", "too few camera parameters", "needs width, height and"),
    _k("kapture-image-size", "records_data image", "another size than its camera", "but camera"),
    _k("kapture-point-file", "records_data sweep", "a point file that does not parse", "the sweep of"),
    _k("kapture-point-time", "records_data sweep", "per-point times past the trajectory", "points fall outside"),
    _k("kapture-depth-size", "records_data depth map", "another size than its camera", "depth map has"),
    _e("e57-missing", "E57 file", "missing", "E57 file not found"),
    _e("e57-not-e57", "E57 file", "not an E57 file", "not a readable E57 file"),
    _e("e57-scan-pose", "E57 scan", "one of several scans without a pose", "cannot be placed in one frame"),
    _e("e57-image-pose", "E57 image", "a pinhole image without a pose", "has no pose"),
    _e("e57-image-blob", "E57 image", "a photo blob that does not decode", "image data is corrupt or truncated"),
    _e("e57-no-pinhole", "E57 file", "no pinhole image (spherical only)", "no pinhole images"),
    _e("e57-poses-image", "--poses JSON", "an image that is not in --images", "image file not found"),
)

BY_ID = {c.id: c for c in CHECKS + MAP_CHECKS + QA_CHECKS + CAPTURE_CHECKS}
assert len(BY_ID) == len(CHECKS) + len(MAP_CHECKS) + len(QA_CHECKS) + len(CAPTURE_CHECKS), "check ids must be unique"


def pairs(table: tuple[Check, ...] = CHECKS) -> list[tuple[Check, str]]:
    """Every (check, command) pair of a table."""
    return [(c, cmd) for c in table for cmd in c.commands]


def markdown_table(table: tuple[Check, ...] = CHECKS, commands: tuple[str, ...] = DATASET_COMMANDS) -> str:
    """A table of docs/input-checks.md: one row per check, one column per command."""
    head = "| input | fault | message contains | " + " | ".join(f"`{c}`" for c in commands) + " |"
    rule = "|---|---|---|" + "---|" * len(commands)
    rows = [head, rule]
    for c in table:
        marks = " | ".join("✓" if cmd in c.commands else "" for cmd in commands)
        rows.append(f"| {c.input} | {c.fault} | `{c.message}` | {marks} |")
    return "\n".join(rows) + "\n"


def markdown_tables() -> str:
    """The four tables, as docs/input-checks.md shows them."""
    return (f"### Datasets ({len(pairs(CHECKS))} pairs)\n\n{markdown_table(CHECKS)}\n"
            f"### Maps ({len(pairs(MAP_CHECKS))} pairs)\n\n{markdown_table(MAP_CHECKS, MAP_COMMANDS)}\n"
            f"### QA outputs ({len(pairs(QA_CHECKS))} pairs)\n\n{markdown_table(QA_CHECKS, QA_COMMANDS)}\n"
            f"### Captures ({len(pairs(CAPTURE_CHECKS))} pairs)\n\n"
            f"{markdown_table(CAPTURE_CHECKS, CAPTURE_COMMANDS)}")


if __name__ == "__main__":
    print(markdown_tables(), end="")
