"""The package layout: limloc never imports limloc_viewer, except the CLI's one lazy entry point."""

from __future__ import annotations

import ast


def _viewer_imports(path):
    """(enclosing function name or None, line) of every import of limloc_viewer in a file."""
    tree = ast.parse(path.read_text(), str(path))
    out = []

    def visit(node, func):
        for child in ast.iter_child_nodes(node):
            f = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else func
            mods = []
            if isinstance(child, ast.Import):
                mods = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.module:
                mods = [child.module]
            if any(m == "limloc_viewer" or m.startswith("limloc_viewer.") for m in mods):
                out.append((func, child.lineno))
            visit(child, f)

    visit(tree, None)
    return out


def test_limloc_imports_the_viewer_in_one_lazy_place(repo_root):
    found = {}
    for path in sorted((repo_root / "limloc").rglob("*.py")):
        hits = _viewer_imports(path)
        if hits:
            found[str(path.relative_to(repo_root))] = hits
    assert list(found) == ["limloc/commands/view.py"], found
    assert [f for f, _ in found["limloc/commands/view.py"]] == ["serve_viewer"]


def test_the_stage_runner_is_the_only_pipeline(repo_root):
    """Only limloc.stages calls the per-image stage functions (lift, refinement, rendering for a map)."""
    callers = {}
    for path in sorted((repo_root / "limloc_viewer").rglob("*.py")) + sorted((repo_root / "limloc").rglob("*.py")):
        text = path.read_text()
        for fn in ("lift_keypoints(", "refine_on_surface(", "keypoint_fates(", "depth_edge_risk("):
            if fn in text:
                callers.setdefault(fn, []).append(str(path.relative_to(repo_root)))
    # Defined in lift/fates, called by the stage runner only.
    assert callers["lift_keypoints("] == ["limloc/lift.py", "limloc/stages.py"]
    assert callers["refine_on_surface("] == ["limloc/lift.py", "limloc/stages.py"]
    assert callers["keypoint_fates("] == ["limloc/fates.py", "limloc/stages.py"]
    assert callers["depth_edge_risk("] == ["limloc/lift.py", "limloc/stages.py"]
