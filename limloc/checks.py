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
READ_CLOUD = ("info", "validate", "build-map", "evaluate", "qa", "refine-poses", "view")
READ_DEPTH = ("validate", "build-map", "evaluate")
# The commands that open a map directory.
MAP_COMMANDS = ("localize", "qa", "view")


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
)

BY_ID = {c.id: c for c in CHECKS}
assert len(BY_ID) == len(CHECKS), "check ids must be unique"


def pairs() -> list[tuple[Check, str]]:
    """Every (check, command) pair of the table."""
    return [(c, cmd) for c in CHECKS for cmd in c.commands]


def markdown_table() -> str:
    """The table of docs/input-checks.md: one row per check, one column per command."""
    head = "| input | fault | message contains | " + " | ".join(f"`{c}`" for c in DATASET_COMMANDS) + " |"
    rule = "|---|---|---|" + "---|" * len(DATASET_COMMANDS)
    rows = [head, rule]
    for c in CHECKS:
        marks = " | ".join("✓" if cmd in c.commands else "" for cmd in DATASET_COMMANDS)
        rows.append(f"| {c.input} | {c.fault} | `{c.message}` | {marks} |")
    return "\n".join(rows) + "\n"
