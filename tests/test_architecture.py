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


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _module_level_imports(path: Path, known: set[str]) -> set[str]:
    """carmcheck modules one file imports when it is imported: the statements at its top level
    (not inside functions, not under ``if TYPE_CHECKING``), resolved to modules of ``known``."""
    out = set()

    def add(name: str) -> None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name:
            out.add(name)

    def visit(body) -> None:
        for node in body:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                visit(node.orelse)
                continue
            if isinstance(node, (ast.If, ast.Try)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
                for h in getattr(node, "handlers", []):
                    visit(h.body)
                continue
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("carmcheck"):
                        add(a.name)
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("carmcheck"):
                for a in node.names:
                    add(f"{node.module}.{a.name}")

    visit(ast.parse(path.read_text()).body)
    return out


def test_no_import_cycle_at_module_level():
    """Importing any module never needs a module that is itself still being imported."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    known = set(files)
    graph = {m: _module_level_imports(p, known) - {m} for m, p in files.items()}
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert graph["carmcheck.study.montecarlo"] >= {"carmcheck.study.batched", "carmcheck.study.trials"}
