"""limloc: LiDAR-image maps for visual localization (the LiM-Loc method)."""

from .errors import LimlocError

__all__ = ["LimlocError"]
__version__ = "0.1.0"
