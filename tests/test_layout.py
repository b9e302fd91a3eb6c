"""The package layout tells the pipeline's story: one package per stage, crossed only
through each package's front door (its `__init__`)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "pipeline"
STAGES = ("ingest", "detect", "segment", "join", "transfer", "review", "jobs", "simulate", "report")
SHARED = ("model", "io")


def _imports(path: Path) -> list[str]:
    return [node.module for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("pipeline")]


def _owner(path: Path) -> str:
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else path.stem


def test_every_package_says_what_it_owns() -> None:
    for init in PACKAGE.glob("*/__init__.py"):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc.split()) >= 10, f"{init}: the docstring says what the package owns"


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_stage_packages_are_entered_through_their_front_door(path: Path) -> None:
    owner = _owner(path)
    for module in _imports(path):
        parts = module.split(".")
        if len(parts) >= 3 and parts[1] in STAGES and parts[1] != owner:
            pytest.fail(f"{path.relative_to(PACKAGE)} imports {module}: import from pipeline.{parts[1]}")
        if owner in SHARED and len(parts) >= 2 and parts[1] in STAGES:
            pytest.fail(f"{path.relative_to(PACKAGE)} ({owner} is shared) imports the stage {module}")


def test_the_cli_only_parses_and_prints() -> None:
    source = (PACKAGE / "cli.py").read_text()
    for reading in ("read_parquet", "read_csv", "read_text", "open(", "json.load", "glob("):
        assert reading not in source, f"cli.py reads files ({reading}): that belongs in jobs/"


# The layers, each importing only from its own and those before it (docs/design.md).
LAYERS = {"model": 0, "io": 1, "ingest": 2, "detect": 2, "segment": 2, "join": 2, "transfer": 2,
          "simulate": 3, "jobs": 4, "report": 4, "review": 4, "accuracy": 5, "cli": 6, "cli_parser": 6,
          "cli_output": 6, "__main__": 6, "__init__": 0}


def _package_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        owner = _owner(path)
        for module in _imports(path):
            parts = module.split(".")
            if len(parts) >= 2 and parts[1] != owner:
                graph.setdefault(owner, set()).add(parts[1])
    return graph


def test_every_module_belongs_to_a_layer() -> None:
    assert {_owner(p) for p in PACKAGE.rglob("*.py")} <= set(LAYERS)


def test_no_package_imports_one_of_a_higher_layer() -> None:
    upward = sorted(f"{a} -> {b}" for a, targets in _package_graph().items() for b in targets
                    if LAYERS[b] > LAYERS[a])
    assert not upward


def test_no_two_packages_import_each_other() -> None:
    graph = _package_graph()
    seen: set[str] = set()

    def cycle_from(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return path[path.index(node):] + [node]
        if node in seen:
            return None
        seen.add(node)
        for nxt in sorted(graph.get(node, ())):
            if (found := cycle_from(nxt, [*path, node])) is not None:
                return found
        return None

    cycles = [c for start in sorted(graph) if (c := cycle_from(start, [])) is not None]
    assert not cycles, cycles


def test_no_test_module_imports_another() -> None:
    """Builders live in tests/builders.py, tests/helpers.py and the other non-test modules."""
    tests = Path(__file__).resolve().parent
    found = sorted(f"{p.name} imports {m}" for p in tests.glob("test_*.py")
                   for node in ast.walk(ast.parse(p.read_text())) if isinstance(node, ast.ImportFrom)
                   for m in [node.module or ""] if m.startswith("tests.test_"))
    assert not found
