"""Importers: external data (RGB-D sequences, COLMAP models) into the native dataset format."""

from .colmap import import_colmap, read_query_list
from .rgbd import RgbdImportConfig, import_rgbd

__all__ = ["RgbdImportConfig", "import_colmap", "import_rgbd", "read_query_list"]
