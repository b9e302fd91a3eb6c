"""docs/data.md, the data dictionary, generated from `schemas/`: every table and view with each
column's type, nullability, integer concept or categorical order, and description; the declared
category orders. `make data-dictionary` rewrites its block (`python -m pipeline.io.data_dictionary
[PAGE]`); tests/test_data_dictionary.py fails when the page is out of date.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from pipeline.io import doc_blocks
from pipeline.io.typed import DICTIONARY_TYPE, PANDAS_INTEGERS
from pipeline.model.schemas import schema_dir

BLOCK = "data dictionary"
PAGE = Path("docs") / "data.md"
# The tables in the order a reader meets them (the rest after, by name).
ORDER = ("participants", "ratings", "explanations", "demonstrations", "weights", "predictions", "summary",
         "tests", "hyperparameters", "features", "detections", "actions", "status")


def _specs(folder: str) -> list[dict[str, Any]]:
    specs = [json.loads(p.read_text()) for p in sorted((schema_dir() / folder).glob("*.json"))]
    def key(spec: dict[str, Any]) -> tuple[int, str]:
        return (ORDER.index(spec["name"]) if spec["name"] in ORDER else len(ORDER), spec["name"])

    return sorted(specs, key=key)


def _type(column: dict[str, Any]) -> str:
    kind = column["type"]
    if kind == DICTIONARY_TYPE:
        return "categorical"
    if kind == f"list<{DICTIONARY_TYPE}>":
        return "list<categorical>"
    return kind


def _typing(column: dict[str, Any]) -> str:
    """The integer concept (and its pandas dtype), or where a categorical's order comes from."""
    if "concept" in column:
        return f"{column['concept']} (pandas `{PANDAS_INTEGERS[column['concept']]}`)"
    if "categories" in column:
        return f"declared: `{column['categories']}`"
    order = column.get("order")
    if order is None:
        return "given: the study's order" if "dictionary" in column["type"] else ""
    return {"natural": "natural (P2 before P10)", "given": "given: the study's order"}.get(
        order, f"by `{order}` (the task's order)")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _table(spec: dict[str, Any], *, view: bool = False) -> list[str]:
    title = f"### `{spec['name']}`" + (f" (view over `{spec['from']}`)" if view else "")
    lines = [title, "", _cell(spec.get("description", "")), "",
             "| column | type | null | concept / order | description |", "|---|---|---|---|---|"]
    for column in spec["columns"]:
        lines.append(f"| `{column['name']}` | {_type(column)} | {'yes' if column.get('nullable') else ''} | "
                     f"{_typing(column)} | {_cell(column.get('description', ''))} |")
    if "answers" in spec:
        answers = spec["answers"]
        lines += ["", f"Then one column per {answers['from']}, typed by kind: "
                  + ", ".join(f"{kind} `{t}`" for kind, t in answers["types"].items())
                  + " (likert answers are the `rating` concept); each field's metadata: "
                  + ", ".join(f"`{m}`" for m in answers["metadata"]) + "."]
    return lines + [""]


def render() -> str:
    """The block's Markdown, from `schemas/` alone (no date: it changes only with the schemas)."""
    categories = json.loads((schema_dir() / "categories.json").read_text())
    lines = ["Generated from `schemas/arrow/*.json`, `schemas/views/*.json` and `schemas/categories.json` "
             "by `make data-dictionary`; edit those, not this block.", "",
             "## Declared orders", "", _cell(categories["description"]), "",
             "| categories | values, in order |", "|---|---|"]
    lines += [f"| `{name}` | {', '.join(f'`{v}`' for v in values)} |"
              for name, values in categories.items() if isinstance(values, list)]
    lines += ["", "Integer concepts (one Arrow type, `int64`, and one pandas dtype each): "
              + ", ".join(f"`{c}` → `{d}`" for c, d in PANDAS_INTEGERS.items()) + ".", "", "## Tables", ""]
    for spec in _specs("arrow"):
        lines += _table(spec)
    lines += ["## Views", ""]
    for spec in _specs("views"):
        lines += _table(spec, view=True)
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    page = Path(args[0]) if args else PAGE
    doc_blocks.read_page(page, BLOCK)  # markers checked before anything is written
    doc_blocks.write_block(page, BLOCK, render())
    print(f"{page}: data dictionary written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
