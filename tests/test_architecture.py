"""The package layout: one folder per pipeline stage, imports pointing down the pipeline only."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "carmcheck"

#: what each stage may import (besides itself); docs/architecture.md draws the same arrows
ALLOWED = {
    "geometry": {"errors"},
    "image": {"errors", "threads"},
    "match": {"errors", "threads", "geometry", "image"},
    "study": {"errors", "parallel", "geometry"},
    "qa": {"errors", "threads", "parallel", "geometry", "image", "match", "study"},
    "store": {"errors", "__init__"},
    "synth": {"errors", "geometry", "match"},
    "reports": {"errors", "geometry", "qa", "study"},
    "node": {"errors", "threads", "parallel", "geometry", "image", "match", "study", "qa", "store",
             "reports"},
    "cli": None,  # the edge: may import any stage
}
TOP_MODULES = {"__init__.py", "__main__.py", "errors.py", "parallel.py", "threads.py"}


def _imported_stages(path: Path) -> set[str]:
    """The carmcheck top-level names one file imports (``carmcheck.X...`` -> ``X``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "carmcheck":
            parts = node.module.split(".")
            out |= {parts[1]} if len(parts) > 1 else {a.name if a.name != "__version__" else "__init__"
                                                     for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names
                    if a.name.startswith("carmcheck.") and a.name.count(".") >= 1}
    return out


def test_no_more_than_three_modules_at_the_top():
    top = {p.name for p in PACKAGE.glob("*.py")}
    assert top <= TOP_MODULES, f"new top-level modules: {sorted(top - TOP_MODULES)}"
    assert len(top - {"__init__.py", "__main__.py"}) <= 3


@pytest.mark.parametrize("stage", sorted(ALLOWED))
def test_stage_imports_point_down_the_pipeline(stage):
    allowed = ALLOWED[stage]
    if allowed is None:
        return
    bad = {}
    for path in (PACKAGE / stage).rglob("*.py"):
        wrong = _imported_stages(path) - allowed - {stage}
        if wrong:
            bad[str(path.relative_to(PACKAGE))] = sorted(wrong)
    assert not bad, f"imports against the pipeline: {bad}"


def test_every_stage_folder_is_known():
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert folders == set(ALLOWED), f"stage folders not in ALLOWED: {sorted(folders ^ set(ALLOWED))}"
