"""Web viewer for limloc maps (viser). Imports limloc; limloc never imports it."""
