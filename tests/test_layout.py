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
