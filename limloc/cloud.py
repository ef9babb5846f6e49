"""Point cloud files: load once into numpy, write atomically."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LimlocError
from .rows import bounds, finite_rows

CLOUD_SUFFIXES = (".ply", ".pcd", ".las", ".laz", ".e57")
# LiDAR sweep files (load_scan): per-point time fields.
SCAN_SUFFIXES = (".ply", ".pcd", ".las", ".laz")


@dataclass(frozen=True)
class Cloud:
    """A registered point cloud in the world frame, metres.

    xyz: (N, 3) float64. rgb: (N, 3) uint8 or None.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        return bounds(self.xyz)


def validate_xyz(xyz: np.ndarray, what: str = "cloud") -> np.ndarray:
    """Return xyz as (N, 3) float64, or raise naming what is wrong."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise LimlocError(f"{what}: points must have shape (N, 3), got {xyz.shape}")
    xyz = xyz.astype(np.float64, copy=False)
    if np.isfinite(xyz).all():  # the common case, without a per-row pass
        return xyz
    bad = ~finite_rows(xyz)
    if bad.any():
        raise LimlocError(f"{what}: {int(bad.sum())} of {len(xyz)} points are NaN or infinite")
    return xyz


def check_cloud_input(path: Path) -> None:
    """LimlocError unless ``path`` is a file of a known cloud format, or a tile store directory:
    what every cloud reader asks first (``limloc tile`` of all its inputs before it reads one)."""
    from .tiles import INDEX, is_store

    if path.is_dir():
        if not is_store(path):
            raise LimlocError(f"{path}: a directory, neither a cloud file nor a tile store ({INDEX} missing)")
    elif not path.is_file():
        raise LimlocError(f"{path}: point cloud file not found")
    elif path.suffix.lower() not in CLOUD_SUFFIXES:
        raise LimlocError(f"{path}: unsupported cloud format {path.suffix.lower()!r} "
                          f"(use {', '.join(CLOUD_SUFFIXES)}, or a tile store)")


# The fewest points a dataset's cloud may hold, read whole or by tiles.
MIN_CLOUD_POINTS = 4


def load_cloud(path: str | os.PathLike, min_points: int = MIN_CLOUD_POINTS) -> Cloud:
    """The cloud of a file (ply/pcd/las/laz, or e57: its scans placed by their poses) or of a tile
    store directory (limloc.tiles), with its checks: LimlocError naming the file."""
    path = Path(path)
    if path.is_dir():
        from .tiles import open_store

        cloud = open_store(path).read_all()
        require_points(path, len(cloud), min_points)
        return cloud
    check_cloud_input(path)
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        las, xyz = read_las(path)
        rgb = None
        if {"red", "green", "blue"} <= set(las.point_format.dimension_names):
            rgb = las_rgb(las, las_sixteen_bit([las]))
    elif suffix == ".ply":
        xyz, rgb = read_ply(path)
    elif suffix == ".e57":
        from .importers.e57 import read_scans

        scans = list(read_scans(path))  # each scan placed by its pose
        xyz = np.vstack([p for p, _ in scans])
        rgb = np.vstack([c for _, c in scans]) if all(c is not None for _, c in scans) else None
    else:
        xyz, rgb, _ = read_pcd(path)
    xyz = validate_xyz(xyz, str(path))
    require_points(path, len(xyz), min_points)
    return Cloud(xyz, rgb)


def require_points(path, n: int, min_points: int = MIN_CLOUD_POINTS) -> None:
    """LimlocError naming ``path`` when its cloud holds fewer than ``min_points`` (read whole or by tiles)."""
    if n < min_points:
        raise LimlocError(f"{path}: cloud has {n} points, need at least {min_points}")


def las_sixteen_bit(records) -> bool:
    """Whether a LAS file's colours are 16-bit, as the format says, from its points (``records``:
    the whole file or its chunks, in any number): some writers store 8-bit values in the 16-bit
    fields, which no header records; a file is 8-bit when no value exceeds 255. Decided for the
    whole file, so that a dark part of a 16-bit file is not taken for 8-bit (stops at the first
    chunk past 255)."""
    for pts in records:
        if len(pts) and max(int(np.max(pts.red)), int(np.max(pts.green)), int(np.max(pts.blue))) > 255:
            return True
    return False


def las_rgb(pts, sixteen_bit: bool) -> np.ndarray:
    """(n, 3) uint8 colours of LAS points (a record or a chunk of one), their 16-bit values
    divided by 256 when the file's colours are 16-bit (:func:`las_sixteen_bit`)."""
    c = np.stack([pts.red, pts.green, pts.blue], axis=1).astype(np.float64)
    return (c / 256.0 if sixteen_bit else c).clip(0, 255).astype(np.uint8)


def read_las(path: Path):
    """(the laspy record, (N, 3) float64 xyz) of a LAS/LAZ file; LimlocError when unreadable."""
    import laspy

    try:
        las = laspy.read(str(path))
    except Exception as e:
        raise LimlocError(f"{path}: unreadable LAS file ({e})") from e
    return las, np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)


def las_file_sixteen_bit(path: Path, chunk: int) -> bool:
    """:func:`las_sixteen_bit` of a LAS/LAZ file read in chunks (False without colours); stops at
    the first chunk past 255. LimlocError when unreadable."""
    import laspy

    try:
        with laspy.open(str(path)) as f:
            if not {"red", "green", "blue"} <= set(f.header.point_format.dimension_names):
                return False
            return las_sixteen_bit(f.chunk_iterator(int(chunk)))
    except Exception as e:
        raise LimlocError(f"{path}: unreadable LAS file ({e})") from e


def iter_las(path: Path, chunk: int, sixteen_bit: bool | None = None):
    """(xyz (n, 3) float64, rgb (n, 3) uint8 or None) chunks of ``chunk`` points of a LAS/LAZ file,
    its colour depth decided for the whole file first (:func:`las_sixteen_bit`, as
    :func:`read_las`'s whole read decides it) unless ``sixteen_bit`` gives it (a survey's, decided
    over all its files); LimlocError when unreadable."""
    import laspy

    # The depth pass stops at the first chunk past 255: one chunk read twice for a 16-bit file.
    sixteen = las_file_sixteen_bit(path, chunk) if sixteen_bit is None else bool(sixteen_bit)
    try:
        with laspy.open(str(path)) as f:
            colours = {"red", "green", "blue"} <= set(f.header.point_format.dimension_names)
            sixteen = colours and sixteen
            for pts in f.chunk_iterator(int(chunk)):
                xyz = np.stack([np.asarray(pts.x), np.asarray(pts.y), np.asarray(pts.z)], axis=1)
                yield validate_xyz(xyz, str(path)), las_rgb(pts, sixteen) if colours else None
    except LimlocError:
        raise
    except Exception as e:
        raise LimlocError(f"{path}: unreadable LAS file ({e})") from e


def read_pcd(path: Path, fields=()) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """((N, 3) float64 xyz, (N, 3) uint8 colours or None, {name: (N,) values} of those of ``fields``
    the file has) of a PCD file (ascii, binary or binary_compressed); LimlocError when unreadable.

    Open3D's tensor reader: its legacy reader returns zeros for binary float64 coordinates
    (a survey's usual type far from the origin). NaN and infinite points are kept for the cloud's
    checks to refuse. Open3D's own warnings are silenced: the error names the file instead.
    """
    import open3d as o3d

    points, data = _pcd_header(path)
    if data == "ascii":
        _check_ascii_pcd(path, points)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.t.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    if "positions" not in pcd.point:
        if points != 0:
            raise LimlocError(f"{path}: unreadable PCD file")
        return np.zeros((0, 3)), None, {}
    xyz = pcd.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    rgb = None
    if "colors" in pcd.point:
        c = pcd.point.colors.numpy().reshape(len(xyz), 3)
        rgb = c if c.dtype == np.uint8 else (np.asarray(c, np.float64) * 255).round().clip(0, 255).astype(np.uint8)
    cols = {n: pcd.point[n].numpy().ravel() for n in fields if n in pcd.point}
    return xyz, rgb, cols


def _pcd_header(path: Path) -> tuple[int | None, str | None]:
    """(POINTS, DATA) of a PCD header, None where the header does not say (not a PCD file)."""
    points = data = None
    with open(path, "rb") as f:
        for _ in range(32):
            tok = f.readline().split()
            if tok[:1] == [b"POINTS"] and len(tok) == 2 and tok[1].isdigit():
                points = int(tok[1])
            if tok[:1] == [b"DATA"]:
                data = tok[1].decode("ascii", "replace").lower() if len(tok) > 1 else None
                break
    return points, data


def _check_ascii_pcd(path: Path, points: int | None) -> None:
    """An ascii PCD's body holds its POINTS rows of numbers: Open3D fills the rows of a short
    file with uninitialised memory and reads a word as 0."""
    with open(path, "rb") as f:
        for line in f:  # to the end of the header (its DATA line, which _pcd_header found)
            if line.lstrip().upper().startswith(b"DATA"):
                break
        rows = [ln.split() for ln in f if ln.strip()]
    if points is None or len(rows) != points:
        raise LimlocError(f"{path}: truncated or malformed PCD file ({len(rows)} data rows, the header says "
                          f"{points} points)")
    width = len(rows[0]) if rows else 0
    for i, r in enumerate(rows):
        if len(r) != width:
            raise LimlocError(f"{path}: malformed PCD file (data row {i + 1} has {len(r)} values, not {width})")
    try:
        np.asarray(rows, dtype=np.float64)
    except ValueError as e:
        raise LimlocError(f"{path}: malformed PCD file ({e})") from None


PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_header(f, path: Path) -> tuple[str, list[tuple[str, int, list]]]:
    if f.readline().strip() != b"ply":
        raise LimlocError(f"{path}: not a PLY file (no 'ply' magic line)")
    fmt, elements = None, []
    while True:
        line = f.readline()
        if not line:
            raise LimlocError(f"{path}: PLY header has no end_header")
        tok = line.decode("ascii", errors="replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append((tok[1], int(tok[2]), []))
            elif tok[0] == "property":
                if not elements:
                    raise LimlocError(f"{path}: PLY property before any element")
                if tok[1] == "list":
                    elements[-1][2].append((tok[4], "list", PLY_TYPES[tok[2]], PLY_TYPES[tok[3]]))
                else:
                    elements[-1][2].append((tok[2], PLY_TYPES[tok[1]]))
            elif tok[0] == "end_header":
                break
        except (IndexError, ValueError, KeyError) as e:
            raise LimlocError(f"{path}: malformed PLY header line {line.strip()[:60]!r}") from e
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise LimlocError(f"{path}: unknown PLY format {fmt!r}")
    return fmt, elements


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices of a PLY file: xyz (N, 3) float64 and rgb (N, 3) uint8 or None."""
    col = ply_vertex_columns(path)
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1).astype(np.float64, copy=False)
    rgb = None
    for keys in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if set(keys) <= set(col):
            c = np.stack([col[k] for k in keys], axis=1)
            if c.dtype == np.uint8:
                rgb = c  # the common case: nothing to round or clip (0.13 s for 1.9M points)
                break
            if np.issubdtype(c.dtype, np.floating) and c.size and c.max() <= 1.0:
                c = c * 255.0
            rgb = np.clip(np.round(c.astype(np.float64)), 0, 255).astype(np.uint8)
            break
    return xyz, rgb


def ply_vertex_columns(path: Path) -> dict[str, np.ndarray]:
    """Every scalar vertex property of a PLY file by name, with x, y, z present.

    Read with numpy, checking the data length against the header, so a truncated file is an
    error rather than points of uninitialised memory.
    """
    with open(path, "rb") as f:
        fmt, elements = _ply_header(f, path)
        offset = f.tell()
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise LimlocError(f"{path}: PLY file has no vertex element")
        vi = names.index("vertex")
        _, count, props = elements[vi]
        if any(len(p) != 2 for p in props):
            raise LimlocError(f"{path}: PLY vertex element has list properties")
        if any(len(p) != 2 for e in elements[:vi] for p in e[2]):
            raise LimlocError(f"{path}: PLY elements before the vertices have list properties")
        prop_names = [p[0] for p in props]
        if not {"x", "y", "z"} <= set(prop_names):
            raise LimlocError(f"{path}: PLY vertices have no x, y, z properties")
        if fmt == "ascii":
            skip = sum(e[1] for e in elements[:vi])
            lines = f.read().decode("ascii", errors="replace").splitlines()[skip : skip + count]
            if len(lines) < count:
                raise LimlocError(f"{path}: truncated PLY file ({len(lines)} of {count} vertex lines)")
            try:
                table = np.array([ln.split()[: len(props)] for ln in lines], dtype=np.float64)
            except ValueError as e:
                raise LimlocError(f"{path}: malformed PLY vertex data ({e})") from e
            if table.shape != (count, len(props)):
                raise LimlocError(f"{path}: malformed PLY vertex data (expected {len(props)} values per line)")
            col = {n: table[:, k] for k, n in enumerate(prop_names)}
        else:
            end = "<" if fmt == "binary_little_endian" else ">"
            dtypes = [np.dtype([(n, end + t) for n, t in e[2]]) for e in elements[: vi + 1]]
            offset += sum(e[1] * d.itemsize for e, d in zip(elements[:vi], dtypes[:vi]))
            need = count * dtypes[vi].itemsize
            have = path.stat().st_size - offset
            if have < need:
                raise LimlocError(f"{path}: truncated PLY file ({max(have, 0)} of {need} vertex data bytes)")
            data = np.fromfile(path, dtype=dtypes[vi], count=count, offset=offset)
            col = {n: data[n] for n in prop_names}
    return col


def save_cloud(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Write a binary PLY (float64 xyz, uint8 rgb) atomically."""
    import open3d as o3d

    path = Path(path)
    xyz = validate_xyz(xyz, str(path))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64) / 255.0)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
        raise LimlocError(f"{path}: could not write point cloud")
    os.replace(tmp, path)


# A per-point time field of a LiDAR sweep, seconds after the sweep's record time (drivers name it
# differently).
POINT_TIME_FIELDS = ("t", "time", "timestamp")


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep in its sensor frame. xyz: (N, 3) float64 metres. time: (N,) float64
    seconds after the record's timestamp, or None when the file has no per-point time."""

    xyz: np.ndarray
    time: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)


def _time_field(columns: dict, path: Path) -> np.ndarray | None:
    for name in POINT_TIME_FIELDS:
        if name in columns:
            t = np.asarray(columns[name], dtype=np.float64)
            if not np.isfinite(t).all():
                raise LimlocError(f"{path}: per-point time field {name!r} has NaN or infinite values")
            return t
    return None


def load_scan(path: str | os.PathLike) -> Scan:
    """A sweep file (ply/pcd/las/laz) with its per-point time when it has one (a ``t``, ``time``
    or ``timestamp`` property of a PLY, an extra dimension of a LAS, a field of a PCD)."""
    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: point file not found")
    suffix = path.suffix.lower()
    if suffix == ".ply":
        col = ply_vertex_columns(path)
        xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)
        time = _time_field(col, path)
    elif suffix in (".las", ".laz"):
        las, xyz = read_las(path)
        extra = set(las.point_format.extra_dimension_names)
        time = _time_field({n: np.asarray(las[n]) for n in POINT_TIME_FIELDS if n in extra}, path)
    elif suffix == ".pcd":
        xyz, _, col = read_pcd(path, POINT_TIME_FIELDS)
        if not len(xyz):
            raise LimlocError(f"{path}: PCD file holds no points")
        time = _time_field(col, path)
    else:
        raise LimlocError(f"{path}: unsupported point file format {suffix!r} (use {', '.join(SCAN_SUFFIXES)})")
    return Scan(validate_xyz(xyz, str(path)), time)


def save_ply(path: str | os.PathLike, xyz: np.ndarray, fields: dict[str, np.ndarray] | None = None,
             dtype: str = "f8") -> None:
    """Write a binary little-endian PLY of x, y, z plus named scalar fields (a sweep's per-point
    ``t``), all as ``dtype`` (``f8`` or ``f4``, as LiDAR drivers write them), atomically."""
    if dtype not in ("f4", "f8"):
        raise LimlocError(f"{path}: PLY dtype must be f4 or f8, got {dtype!r}")
    path = Path(path)
    xyz = validate_xyz(xyz, str(path))
    fields = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in (fields or {}).items()}
    for k, v in fields.items():
        if len(v) != len(xyz):
            raise LimlocError(f"{path}: field {k!r} has {len(v)} values for {len(xyz)} points")
    ply_type = {"f4": "float", "f8": "double"}[dtype]
    dtype = np.dtype([(n, "<" + dtype) for n in ("x", "y", "z", *fields)])
    rows = np.empty(len(xyz), dtype)
    for k, n in enumerate("xyz"):
        rows[n] = xyz[:, k]
    for k, v in fields.items():
        rows[k] = v
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}"]
    header += [f"property {ply_type} {n}" for n in dtype.names] + ["end_header"]
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        rows.tofile(f)
    os.replace(tmp, path)
